use autorecon_neus::field::{BackgroundField, FieldConfig, ForegroundField, init_rng};
use autorecon_neus::{Preset, TrainConfig};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::time::Instant;
fn t<F: FnMut()>(name: &str, mut f: F) {
    f();
    let s = Instant::now();
    for _ in 0..5 {
        f();
    }
    println!("{name}: {:.1} ms", s.elapsed().as_secs_f64() * 200.0);
}
fn main() {
    let c: FieldConfig = TrainConfig::preset(Preset::Preview).field;
    let vm = VarMap::new();
    let mut rng = init_rng(0);
    let fg = ForegroundField::new(&c, &vm, &Device::Cpu, &mut rng).unwrap();
    let bg = BackgroundField::new(&c, &vm, &Device::Cpu, &mut rng).unwrap();
    let n = 33280;
    let p = Tensor::rand(-1f32, 1f32, (n, 3), &Device::Cpu).unwrap();
    let sh = Tensor::rand(-1f32, 1f32, (n, 16), &Device::Cpu).unwrap();
    let pb = Tensor::rand(-2f32, 2f32, (12288, 3), &Device::Cpu).unwrap();
    let shb = Tensor::rand(-1f32, 1f32, (12288, 16), &Device::Cpu).unwrap();
    t("fg geometry fwd", || {
        let _ = fg.geometry(&p).unwrap();
    });
    t("fg geometry fwd+bwd", || {
        let (s, f) = fg.geometry(&p).unwrap();
        (s.sum_all().unwrap() + f.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
    t("fg geometry+color fwd+bwd", || {
        let (s, f) = fg.geometry(&p).unwrap();
        let col = fg.color(&f, &sh).unwrap();
        (s.sum_all().unwrap() + col.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
    t("bg fwd+bwd", || {
        let (d, col) = bg.forward(&pb, &shb).unwrap();
        (d.sum_all().unwrap() + col.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
    });
    let pe = Tensor::rand(-1f32, 1f32, (1024, 3), &Device::Cpu).unwrap();
    t("eikonal fwd+bwd", || {
        let g = fg.sdf_gradient(&pe, 4e-3).unwrap();
        g.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    });
}
