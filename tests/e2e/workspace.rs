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

#[test]
fn the_profile_scan_reads_quoted_and_bare_names() {
    let manifest = "[profile.dev]\nopt-level = 1\n[profile.dev.package.\"*\"]\n\
                    [profile.dev.package.gemm-f32]\n[profile.test.package.\"candle-core\"]\n";
    assert_eq!(profile_packages(manifest), vec!["gemm-f32", "candle-core"]);
    let lock = "[[package]]\nname = \"gemm-f32\"\nversion = \"0.19.0\"\n";
    assert!(locked_packages(lock).contains("gemm-f32"));
    assert!(!locked_packages(lock).contains("candle-core"));
}
