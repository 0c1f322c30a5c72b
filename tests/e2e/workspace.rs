//! Checks on the workspace's own files.

use std::collections::HashSet;
use std::path::Path;

/// The names under `[profile.<name>.package.<package>]` in a manifest, `"*"` left out.
fn profile_packages(manifest: &str) -> Vec<String> {
    manifest
        .lines()
        .filter_map(|line| {
            let header = line.trim().strip_prefix("[profile.")?.strip_suffix(']')?;
            let (_, package) = header.split_once(".package.")?;
            let package = package.trim_matches('"');
            (package != "*").then(|| package.to_owned())
        })
        .collect()
}

/// The package names a lock file lists.
fn locked_packages(lock: &str) -> HashSet<String> {
    lock.lines()
        .filter_map(|line| line.strip_prefix("name = \""))
        .filter_map(|rest| rest.strip_suffix('"'))
        .map(str::to_owned)
        .collect()
}

#[test]
fn every_package_a_profile_names_is_in_the_lock_file() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let lock = std::fs::read_to_string(root.join("Cargo.lock")).unwrap();
    let named = profile_packages(&manifest);
    assert!(named.len() > 10, "{named:?}");
    let locked = locked_packages(&lock);
    let stale: Vec<&String> = named.iter().filter(|p| !locked.contains(*p)).collect();
    assert!(
        stale.is_empty(),
        "Cargo.toml sets profiles for packages that are no longer in the dependency tree, so \
         those settings apply to nothing: {stale:?}; remove them, or name what replaced them"
    );
}

/// Families of crates whose kernels do the numeric work; a dependency change that adds or renames
/// one of them must give it an entry, or it silently builds at the dev profile's level.
const KERNEL_FAMILIES: [&str; 5] = ["gemm", "nano-gemm", "private-gemm", "faer", "pulp"];

/// Build-time helpers in those families: they run in the compiler, not in a test.
fn is_build_helper(package: &str) -> bool {
    ["-codegen", "-macros", "-flag"]
        .iter()
        .any(|suffix| package.ends_with(suffix))
}

/// The packages `[profile.dev.package.<package>]` builds at `opt-level = 3`.
fn dev_packages_at_opt_level_3(manifest: &str) -> HashSet<String> {
    let mut fast = HashSet::new();
    let mut current: Option<String> = None;
    for line in manifest.lines().map(str::trim) {
        if line.starts_with('[') {
            current = line
                .strip_prefix("[profile.dev.package.")
                .and_then(|rest| rest.strip_suffix(']'))
                .map(|package| package.trim_matches('"').to_owned());
        } else if let Some(package) = &current
            && line.replace(' ', "") == "opt-level=3"
        {
            fast.insert(package.clone());
        }
    }
    fast
}

#[test]
fn every_numeric_kernel_crate_in_the_lock_file_is_built_optimised() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let lock = std::fs::read_to_string(root.join("Cargo.lock")).unwrap();
    let fast = dev_packages_at_opt_level_3(&manifest);
    let mut kernels: Vec<String> = locked_packages(&lock)
        .into_iter()
        .filter(|p| KERNEL_FAMILIES.iter().any(|family| p.starts_with(family)))
        .filter(|p| !is_build_helper(p))
        .collect();
    kernels.sort();
    assert!(kernels.len() > 10, "{kernels:?}");
    let slow: Vec<&String> = kernels.iter().filter(|p| !fast.contains(*p)).collect();
    assert!(
        slow.is_empty(),
        "these numeric crates build at the dev profile's opt-level 1, which makes the training \
         tests several times slower: {slow:?}; give each a [profile.dev.package.NAME] block \
         with opt-level = 3 in Cargo.toml"
    );
}

#[test]
fn the_opt_level_scan_reads_only_dev_package_blocks() {
    let manifest = "[profile.dev]\nopt-level = 1\n[profile.dev.package.gemm]\nopt-level = 3\n\
                    [profile.dev.package.\"faer\"]\nopt-level=3\n[profile.dev.package.pulp]\n\
                    opt-level = 1\n[profile.release.package.rayon]\nopt-level = 3\n";
    let fast = dev_packages_at_opt_level_3(manifest);
    assert!(fast.contains("gemm") && fast.contains("faer"), "{fast:?}");
    assert!(
        !fast.contains("pulp") && !fast.contains("rayon"),
        "{fast:?}"
    );
    assert!(is_build_helper("nano-gemm-codegen") && !is_build_helper("nano-gemm-f32"));
}

#[test]
fn the_profile_scan_reads_quoted_and_bare_names() {
    let manifest = "[profile.dev]\nopt-level = 1\n[profile.dev.package.\"*\"]\n\
                    [profile.dev.package.gemm-f32]\n[profile.test.package.\"candle-core\"]\n";
    assert_eq!(profile_packages(manifest), vec!["gemm-f32", "candle-core"]);
    let lock = "[[package]]\nname = \"gemm-f32\"\nversion = \"0.19.0\"\n";
    assert!(locked_packages(lock).contains("gemm-f32"));
    assert!(!locked_packages(lock).contains("candle-core"));
}

#[test]
fn the_compose_file_follows_the_compose_schema_and_starts_what_it_names() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let output = std::process::Command::new("python3")
        .arg(root.join("tests/tools/compose-check.py"))
        .arg(root.join("docker-compose.yml"))
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "docker-compose.yml (run scripts/setup.sh if the schema is missing):\n{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}
