//! Progress in COLMAP's console output, and the wrap-around pair list.

/// What a COLMAP step prints as it goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepKind {
    /// `Processed file [i/N]`
    Extraction,
    /// `Matching block [i/N]`, `Matching block [a/b, c/d]`, `Matching image [i/N]`
    Matching,
    /// `Registering image #id (n)`, `Triangulating image #id (n)`: n images so far
    Mapping,
    /// `Undistorting image [i/N]`
    Undistortion,
}

/// Parses one line of output into (done, total), where total is `frames` for mapping.
pub fn parse_progress(kind: StepKind, line: &str, frames: usize) -> Option<(usize, usize)> {
    match kind {
        StepKind::Extraction => bracket_after(line, "Processed file ["),
        StepKind::Undistortion => bracket_after(line, "Undistorting image ["),
        StepKind::Matching => {
            if let Some(i) = line.find("Matching block [") {
                let inner = bracket_inner(&line[i + "Matching block [".len()..])?;
                let mut parts = inner.split(',');
                let (a, b) = fraction(parts.next()?)?;
                match parts.next() {
                    None => Some((a, b)),
                    Some(second) => {
                        let (c, d) = fraction(second)?;
                        Some(((a.checked_sub(1)?) * d + c, b * d))
                    }
                }
            } else {
                bracket_after(line, "Matching image [")
            }
        }
        StepKind::Mapping => {
            let rest = ["Registering image #", "Triangulating image #"]
                .iter()
                .find_map(|p| line.find(p).map(|i| &line[i + p.len()..]))?;
            let open = rest.find('(')?;
            let close = rest[open..].find(')')? + open;
            let n: usize = rest[open + 1..close].trim().parse().ok()?;
            Some((n.min(frames), frames))
        }
    }
    .filter(|&(done, total)| total > 0 && done <= total)
}

fn bracket_inner(s: &str) -> Option<&str> {
    s.find(']').map(|end| &s[..end])
}

fn bracket_after(line: &str, prefix: &str) -> Option<(usize, usize)> {
    let i = line.find(prefix)?;
    fraction(bracket_inner(&line[i + prefix.len()..])?)
}

fn fraction(s: &str) -> Option<(usize, usize)> {
    let (a, b) = s.split_once('/')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// Pairs that close an orbit: each of the last `k` frames with each of the first `k`,
/// leaving out pairs that sequential matching with `overlap` already covers.
/// Indices into the sorted frame list, (later, earlier).
pub fn wraparound_pairs(frames: usize, k: usize, overlap: usize) -> Vec<(usize, usize)> {
    let k = k.min(frames);
    let mut pairs = Vec::new();
    for i in frames - k..frames {
        for j in 0..k {
            if i > j && i - j > overlap {
                pairs.push((i, j));
            }
        }
    }
    pairs
}

/// The `matches_importer --match_type pairs` file: one "name1 name2" per line.
pub fn pairs_file(names: &[String], pairs: &[(usize, usize)]) -> String {
    let mut s = String::new();
    for &(i, j) in pairs {
        s.push_str(&names[i]);
        s.push(' ');
        s.push_str(&names[j]);
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_colmap_progress_lines() {
        use StepKind::*;
        assert_eq!(
            parse_progress(Extraction, "Processed file [3/48]", 48),
            Some((3, 48))
        );
        assert_eq!(
            parse_progress(
                Extraction,
                "I20261201 12:00:00.1 feature_extraction.cc:2] Processed file [12/12]",
                12
            ),
            Some((12, 12))
        );
        assert_eq!(
            parse_progress(Extraction, "  Name:            000.png", 12),
            None
        );
        assert_eq!(
            parse_progress(Matching, "Matching block [2/5, 3/5] in 1.2s", 48),
            Some((8, 25))
        );
        assert_eq!(
            parse_progress(Matching, "Matching block [1/1, 1/1]", 48),
            Some((1, 1))
        );
        assert_eq!(
            parse_progress(Matching, "Matching block [4/9]", 200),
            Some((4, 9))
        );
        assert_eq!(
            parse_progress(Matching, "Matching image [17/200]", 200),
            Some((17, 200))
        );
        assert_eq!(parse_progress(Matching, "Matching block [x/9]", 200), None);
        assert_eq!(
            parse_progress(Mapping, "Registering image #14 (5)", 48),
            Some((5, 48))
        );
        assert_eq!(
            parse_progress(Mapping, "Triangulating image #3 (2)", 10),
            Some((2, 10))
        );
        assert_eq!(
            parse_progress(Mapping, "Registering image #14 (99)", 48),
            Some((48, 48))
        );
        assert_eq!(
            parse_progress(Mapping, "Bundle adjustment report", 48),
            None
        );
        assert_eq!(
            parse_progress(Undistortion, "Undistorting image [7/40]", 40),
            Some((7, 40))
        );
        assert_eq!(
            parse_progress(Undistortion, "Undistorting image [9/4]", 4),
            None
        );
    }

    #[test]
    fn wraparound_pairs_close_the_loop_without_repeats() {
        let p = wraparound_pairs(200, 10, 10);
        assert_eq!(p.len(), 100);
        assert!(p.contains(&(199, 0)) && p.contains(&(190, 9)));
        // Short clip: pairs within the sequential overlap are left out; no self pairs.
        let p = wraparound_pairs(15, 10, 10);
        assert!(p.iter().all(|&(i, j)| i > j && i - j > 10));
        assert!(p.contains(&(14, 0)) && p.contains(&(14, 3)) && !p.contains(&(14, 4)));
        assert!(wraparound_pairs(5, 10, 10).is_empty());
        assert!(wraparound_pairs(0, 10, 10).is_empty());
        let names: Vec<String> = (0..3).map(|i| format!("{i:03}.png")).collect();
        assert_eq!(pairs_file(&names, &[(2, 0)]), "002.png 000.png\n");
    }
}
