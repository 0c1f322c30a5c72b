//! Adam on host memory. Hash-grid tables are updated lazily: an entry whose gradient is
//! exactly zero this step (no sample touched it) keeps its value and moments, as Instant-NGP
//! does, which also keeps a large table's step cheap. A table whose grid collects its own
//! gradient ([`TableGradient`]) is updated from that buffer, which the step clears.

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::Arc;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, Device, InplaceOp1, InplaceOp2, Layout, Tensor, Var, bail};
use rayon::prelude::*;

use crate::hashgrid::TableGradient;

struct Slot {
    name: String,
    var: Var,
    first: Vec<f32>,
    second: Vec<f32>,
    sparse: bool,
    lr_scale: f64,
    eps: f32,
    collected: Option<Arc<TableGradient>>,
}

pub struct Adam {
    slots: Vec<Slot>,
    beta1: f32,
    beta2: f32,
    steps: i32,
}

impl Adam {
    pub fn new() -> Self {
        Self {
            slots: Vec::new(),
            beta1: 0.9,
            beta2: 0.99,
            steps: 0,
        }
    }

    /// Adds a variable under a name unique to it; `sparse` for hash tables, `lr_scale`
    /// multiplies the step's rate.
    pub fn add(&mut self, name: &str, var: Var, sparse: bool, lr_scale: f64) {
        let n = var.elem_count();
        self.slots.push(Slot {
            name: name.to_owned(),
            var,
            first: vec![0.0; n],
            second: vec![0.0; n],
            sparse,
            lr_scale,
            eps: if sparse { 1e-15 } else { 1e-8 },
            collected: None,
        });
    }

    /// Takes the gradient of the variable added as `name` from `gradient` (its grid collects
    /// it) instead of from the backward's gradients; false when there is no such variable.
    pub fn collect_from(&mut self, name: &str, gradient: Arc<TableGradient>) -> bool {
        match self.slots.iter_mut().find(|slot| slot.name == name) {
            Some(slot) => {
                slot.collected = Some(gradient);
                true
            }
            None => false,
        }
    }

    pub fn step(&mut self, grads: &GradStore, lr: f64) -> candle_core::Result<()> {
        self.steps += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.steps);
        let c2 = 1.0 - b2.powi(self.steps);
        for slot in &mut self.slots {
            let grad = match &slot.collected {
                Some(_) => None,
                None => match grads.get(slot.var.as_tensor()) {
                    Some(grad) => Some(grad),
                    None => continue,
                },
            };
            let update = AdamUpdate {
                moments: RefCell::new((&mut slot.first, &mut slot.second)),
                rate: (lr * slot.lr_scale) as f32,
                b1,
                b2,
                c1,
                c2,
                eps: slot.eps,
                sparse: slot.sparse,
            };
            let Some(grad) = grad else {
                let collected = slot
                    .collected
                    .as_ref()
                    .expect("no gradient but a collected one");
                let mut grad = collected.lock();
                slot.var.as_tensor().inplace_op1(&CollectedUpdate {
                    update,
                    grad: RefCell::new(&mut grad),
                })?;
                continue;
            };
            if slot.var.device().is_cpu() {
                slot.var
                    .as_tensor()
                    .inplace_op2(&grad.contiguous()?, &update)?;
            } else {
                // Host round trip for other devices, which have no kernel for the update.
                let g: Vec<f32> = grad.flatten_all()?.to_vec1()?;
                let mut theta: Vec<f32> = slot.var.as_tensor().flatten_all()?.to_vec1()?;
                update.apply(&mut theta, &g)?;
                let shape = slot.var.shape().clone();
                slot.var
                    .set(&Tensor::from_vec(theta, shape, slot.var.device())?)?;
            }
        }
        Ok(())
    }

    /// Forgets the moments and the step count, as if no step had been taken.
    pub fn reset(&mut self) {
        for slot in &mut self.slots {
            slot.first.fill(0.0);
            slot.second.fill(0.0);
        }
        self.steps = 0;
    }

    /// Steps taken so far (the bias correction's exponent).
    pub fn steps(&self) -> u32 {
        self.steps as u32
    }

    /// The moments of every variable (`<name>.m`, `<name>.v`) and the step count (`steps`),
    /// for a checkpoint.
    pub fn state(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for slot in &self.slots {
            let n = slot.first.len();
            out.insert(
                format!("{}.m", slot.name),
                Tensor::from_slice(&slot.first, n, &Device::Cpu)?,
            );
            out.insert(
                format!("{}.v", slot.name),
                Tensor::from_slice(&slot.second, n, &Device::Cpu)?,
            );
        }
        out.insert(
            "steps".into(),
            Tensor::from_slice(&[self.steps as u32], 1, &Device::Cpu)?,
        );
        Ok(out)
    }

    /// Takes the moments and step count back from [`Adam::state`]; nothing changes unless
    /// every variable's moments are there with its size.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>) -> Result<(), String> {
        let read = |key: &str, n: usize| -> Result<Vec<f32>, String> {
            let t = state
                .get(key)
                .ok_or_else(|| format!("no optimiser state for {key}"))?;
            let v: Vec<f32> = t
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .map_err(|e| format!("{key}: {e}"))?;
            if v.len() != n {
                return Err(format!("{key}: {} values, expected {n}", v.len()));
            }
            Ok(v)
        };
        let mut moments = Vec::with_capacity(self.slots.len());
        for slot in &self.slots {
            let n = slot.first.len();
            moments.push((
                read(&format!("{}.m", slot.name), n)?,
                read(&format!("{}.v", slot.name), n)?,
            ));
        }
        let steps = state
            .get("steps")
            .and_then(|t| {
                t.flatten_all()
                    .ok()?
                    .to_vec1::<u32>()
                    .ok()?
                    .first()
                    .copied()
            })
            .ok_or_else(|| "no optimiser step count".to_string())?;
        for (slot, (m, v)) in self.slots.iter_mut().zip(moments) {
            slot.first = m;
            slot.second = v;
        }
        self.steps = steps as i32;
        Ok(())
    }
}

/// One Adam step of a variable, written into its storage: no copy of the parameters, the
/// gradient or the result.
struct AdamUpdate<'a> {
    moments: RefCell<(&'a mut Vec<f32>, &'a mut Vec<f32>)>,
    rate: f32,
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    eps: f32,
    sparse: bool,
}

impl InplaceOp2 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let (CpuStorage::F32(theta), CpuStorage::F32(g)) = (s1, s2) else {
            bail!("adam: f32 parameters and gradient expected")
        };
        let (Some((p0, p1)), Some((g0, g1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            bail!("adam: contiguous parameters and gradient expected")
        };
        self.apply(&mut theta[p0..p1], &g[g0..g1])
    }
}

/// [`AdamUpdate`] from a collected gradient, which it leaves zero.
struct CollectedUpdate<'a, 'g> {
    update: AdamUpdate<'a>,
    grad: RefCell<&'g mut Vec<f32>>,
}

impl InplaceOp1 for CollectedUpdate<'_, '_> {
    fn name(&self) -> &'static str {
        "adam-collected"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        let CpuStorage::F32(theta) = s else {
            bail!("adam: f32 parameters expected")
        };
        let Some((p0, p1)) = l.contiguous_offsets() else {
            bail!("adam: contiguous parameters expected")
        };
        let mut grad = self.grad.borrow_mut();
        self.update.apply(&mut theta[p0..p1], &grad)?;
        grad.par_chunks_mut(16_384).for_each(|chunk| {
            chunk
                .iter_mut()
                .filter(|g| **g != 0.0)
                .for_each(|g| *g = 0.0)
        });
        Ok(())
    }
}

impl AdamUpdate<'_> {
    fn apply(&self, theta: &mut [f32], g: &[f32]) -> candle_core::Result<()> {
        let mut moments = self.moments.borrow_mut();
        let (first, second) = &mut *moments;
        if theta.len() != g.len() || first.len() != theta.len() {
            bail!(
                "adam: {} parameters, {} gradients, {} moments",
                theta.len(),
                g.len(),
                first.len()
            )
        }
        let Self {
            rate,
            b1,
            b2,
            c1,
            c2,
            eps,
            sparse,
            ..
        } = *self;
        theta
            .par_chunks_mut(4096)
            .zip(first.par_chunks_mut(4096))
            .zip(second.par_chunks_mut(4096))
            .zip(g.par_chunks(4096))
            .for_each(|(((p, m), v), g)| {
                for i in 0..p.len() {
                    let gi = g[i];
                    if sparse && gi == 0.0 {
                        continue;
                    }
                    m[i] = b1 * m[i] + (1.0 - b1) * gi;
                    v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                    let m_hat = m[i] / c1;
                    let v_hat = v[i] / c2;
                    p[i] -= rate * m_hat / (v_hat.sqrt() + eps);
                }
            });
        Ok(())
    }
}

impl Default for Adam {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn minimises_a_quadratic_and_sparse_entries_without_gradient_stay() {
        let dense = Var::new(&[3.0f32, -2.0], &Device::Cpu).unwrap();
        let table = Var::new(&[1.0f32, 5.0], &Device::Cpu).unwrap();
        let mut adam = Adam::new();
        adam.add("dense", dense.clone(), false, 1.0);
        adam.add("table", table.clone(), true, 1.0);
        let mask = Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap();
        for _ in 0..500 {
            let loss = (dense.as_tensor().sqr().unwrap().sum_all().unwrap()
                + table
                    .as_tensor()
                    .mul(&mask)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap())
            .unwrap();
            adam.step(&loss.backward().unwrap(), 0.05).unwrap();
        }
        let d: Vec<f32> = dense.as_tensor().to_vec1().unwrap();
        let t: Vec<f32> = table.as_tensor().to_vec1().unwrap();
        assert!(d.iter().all(|x| x.abs() < 0.05), "{d:?}");
        assert!(t[0].abs() < 0.05 && t[1] == 5.0, "{t:?}");
    }

    #[test]
    fn a_collected_table_gradient_steps_as_the_backward_one_and_is_cleared() {
        use crate::hashgrid::{GridLayout, HashGrid, HashGridConfig};
        let config = HashGridConfig {
            levels: 3,
            log2_table_size: 8,
            base_resolution: 2,
            finest_resolution: 16,
            ..HashGridConfig::default()
        };
        let entries = GridLayout::new(&config).entries();
        let start = Tensor::rand(-0.1f32, 0.1, (entries, 2), &Device::Cpu).unwrap();
        let points = Tensor::rand(0f32, 1.0, (40, 3), &Device::Cpu).unwrap();
        let mut tables = Vec::new();
        let mut sink = None;
        for collect in [false, true] {
            let var = Var::from_tensor(&start).unwrap();
            let mut grid = HashGrid::from_table(&config, var.as_tensor().clone()).unwrap();
            let mut adam = Adam::new();
            adam.add("grid.table", var.clone(), true, 1.0);
            if collect {
                let gradient = grid.collect_gradient();
                assert!(adam.collect_from("grid.table", gradient.clone()));
                assert!(!adam.collect_from("other", gradient.clone()));
                sink = Some(gradient);
            }
            for _ in 0..3 {
                let loss = grid
                    .forward(&points)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap();
                adam.step(&loss.backward().unwrap(), 0.01).unwrap();
            }
            tables.push(
                var.as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap(),
            );
        }
        let before: Vec<f32> = start.flatten_all().unwrap().to_vec1().unwrap();
        let moved = tables[0]
            .iter()
            .zip(&before)
            .filter(|(a, b)| a != b)
            .count();
        assert!(moved > 10, "{moved} entries moved");
        for (a, b) in tables[0].iter().zip(&tables[1]) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert!(sink.unwrap().lock().iter().all(|g| *g == 0.0));
    }

    #[test]
    fn state_round_trips_and_a_mismatch_changes_nothing() {
        let var = Var::new(&[3.0f32, -2.0], &Device::Cpu).unwrap();
        let mut adam = Adam::new();
        adam.add("w", var.clone(), false, 1.0);
        for _ in 0..3 {
            let loss = var.as_tensor().sqr().unwrap().sum_all().unwrap();
            adam.step(&loss.backward().unwrap(), 0.1).unwrap();
        }
        let state = adam.state().unwrap();
        let mut other = Adam::new();
        other.add("w", var.clone(), false, 1.0);
        other.restore(&state).unwrap();
        assert_eq!(other.steps(), 3);
        let m = |a: &Adam| a.state().unwrap()["w.m"].to_vec1::<f32>().unwrap();
        assert_eq!(m(&other), m(&adam));
        assert_ne!(m(&other), vec![0.0, 0.0]);

        let mut wrong = Adam::new();
        wrong.add(
            "w",
            Var::new(&[1.0f32; 3], &Device::Cpu).unwrap(),
            false,
            1.0,
        );
        assert!(wrong.restore(&state).is_err());
        assert_eq!(wrong.steps(), 0);
        assert_eq!(m(&wrong), vec![0.0; 3]);
    }
}
