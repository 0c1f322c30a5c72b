mod common;

use std::fs;

use autorecon_media::{MediaError, ZipLimits, inspect_zip};
use common::{Entry, checker, png, zip};

fn frame() -> Vec<u8> {
    png(&checker(16, 12, 20, 100))
}

fn invalid(entries: &[Entry<'_>], limits: &ZipLimits) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frames.zip");
    zip(&path, entries);
    match inspect_zip(&path, limits) {
        Err(err @ MediaError::Invalid(_)) => {
            assert!(err.is_user_error());
            err.to_string()
        }
        other => panic!("expected invalid input, got {other:?}"),
    }
}

#[test]
fn accepts_images_and_ignores_litter() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frames.zip");
    zip(
        &path,
        &[
            Entry::Dir("frames/"),
            Entry::File("frames/001.png", frame()),
            Entry::File("frames/002.PNG", frame()),
            Entry::File("frames/003.jpg", frame()),
            Entry::File("__MACOSX/frames/._001.png", b"resource fork".to_vec()),
            Entry::File("frames/.DS_Store", b"finder".to_vec()),
        ],
    );
    let info = inspect_zip(&path, &ZipLimits::default()).unwrap();
    assert_eq!(info.image_count, 3);
}

#[test]
fn refuses_parent_dir_entry() {
    let message = invalid(
        &[
            Entry::File("a.png", frame()),
            Entry::File("../evil.png", frame()),
        ],
        &ZipLimits::default(),
    );
    assert!(message.contains("\"../evil.png\""), "{message}");
}

#[test]
fn refuses_absolute_entry() {
    let message = invalid(
        &[Entry::File("/tmp/evil.png", frame())],
        &ZipLimits::default(),
    );
    assert!(message.contains("absolute path"), "{message}");
    let message = invalid(
        &[Entry::File("C:/evil.png", frame())],
        &ZipLimits::default(),
    );
    assert!(message.contains("drive letter"), "{message}");
    let message = invalid(
        &[Entry::File("a\\..\\evil.png", frame())],
        &ZipLimits::default(),
    );
    assert!(message.contains("backslash"), "{message}");
}

#[test]
fn refuses_symlink() {
    let message = invalid(
        &[
            Entry::File("a.png", frame()),
            Entry::Symlink("b.png", "/etc/passwd"),
        ],
        &ZipLimits::default(),
    );
    assert!(
        message.contains("\"b.png\"") && message.contains("symbolic link"),
        "{message}"
    );
}

#[test]
fn refuses_non_image() {
    let message = invalid(
        &[
            Entry::File("a.png", frame()),
            Entry::File("notes.txt", b"hello".to_vec()),
        ],
        &ZipLimits::default(),
    );
    assert!(message.contains("\"notes.txt\""), "{message}");
}

#[test]
fn refuses_too_many_entries() {
    let limits = ZipLimits {
        max_entries: 2,
        ..ZipLimits::default()
    };
    let message = invalid(
        &[
            Entry::File("a.png", frame()),
            Entry::File("b.png", frame()),
            Entry::File("c.png", frame()),
        ],
        &limits,
    );
    assert!(message.contains("3 entries"), "{message}");
}

#[test]
fn refuses_oversized_entries() {
    let big = ZipLimits {
        max_entry_bytes: 100,
        ..ZipLimits::default()
    };
    invalid(&[Entry::File("a.png", frame())], &big);
    let total = ZipLimits {
        max_total_bytes: frame().len() as u64 * 2,
        ..ZipLimits::default()
    };
    let three = [
        Entry::File("a.png", frame()),
        Entry::File("b.png", frame()),
        Entry::File("c.png", frame()),
    ];
    let message = invalid(&three, &total);
    assert!(message.contains("add up to more than"), "{message}");
}

#[test]
fn refuses_empty_zip() {
    let message = invalid(&[], &ZipLimits::default());
    assert!(message.contains("no jpg or png images"), "{message}");
    let message = invalid(&[Entry::Dir("frames/")], &ZipLimits::default());
    assert!(message.contains("no jpg or png images"), "{message}");
}

#[test]
fn refuses_non_zip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frames.zip");
    fs::write(&path, b"this is not a zip archive at all").unwrap();
    let err = inspect_zip(&path, &ZipLimits::default()).unwrap_err();
    assert!(matches!(err, MediaError::Invalid(_)), "{err:?}");
}
