//! Checking an uploaded zip of frames without extracting it, and reading its entries with
//! real byte limits.

use std::cmp::Ordering;
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::Path;

use zip::{CompressionMethod, ZipArchive};

use crate::MediaError;
use crate::error::lowercase_first;

/// Bounds on an uploaded zip. The byte limits hold for the sizes the archive declares and
/// again for the bytes actually decompressed.
#[derive(Debug, Clone)]
pub struct ZipLimits {
    pub max_entries: usize,
    pub max_entry_bytes: u64,
    pub max_total_bytes: u64,
}

impl Default for ZipLimits {
    fn default() -> Self {
        Self {
            max_entries: 10_000,
            max_entry_bytes: 100 * 1024 * 1024,
            max_total_bytes: 8 * 1024 * 1024 * 1024,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ZipInfo {
    pub image_count: usize,
}

/// Checks that `path` is a zip of JPEG/PNG frames that is safe to extract.
pub fn inspect_zip(path: &Path, limits: &ZipLimits) -> Result<ZipInfo, MediaError> {
    let archive = open(path)?;
    let entries = scan(&archive, limits)?;
    Ok(ZipInfo {
        image_count: entries.len(),
    })
}

pub(crate) type Archive = ZipArchive<BufReader<File>>;

pub(crate) fn open(path: &Path) -> Result<Archive, MediaError> {
    let file = File::open(path)?;
    ZipArchive::new(BufReader::new(file)).map_err(|err| {
        MediaError::invalid(format!(
            "the file is not a readable zip archive ({}): upload a zip of jpg or png frames",
            lowercase_first(&err.to_string())
        ))
    })
}

#[derive(Debug, Clone)]
pub(crate) struct ImageEntry {
    /// Position in the archive's central directory.
    pub index: usize,
    pub name: String,
}

const S_IFMT: u32 = 0o170_000;
const S_IFREG: u32 = 0o100_000;
const S_IFDIR: u32 = 0o040_000;
const S_IFLNK: u32 = 0o120_000;

/// Validates every entry and returns the image entries in natural name order.
pub(crate) fn scan<R: Read + Seek>(
    archive: &ZipArchive<R>,
    limits: &ZipLimits,
) -> Result<Vec<ImageEntry>, MediaError> {
    if archive.len() > limits.max_entries {
        return Err(MediaError::invalid(format!(
            "the zip archive has {} entries, more than the limit of {}: upload fewer images",
            archive.len(),
            limits.max_entries
        )));
    }
    if archive.has_duplicate_names() {
        return Err(MediaError::invalid(
            "the zip archive holds several entries with the same name: create it again without duplicates",
        ));
    }
    let mut images = Vec::new();
    let mut total = 0u64;
    for index in 0..archive.len() {
        let entry = archive.by_index_data(index).map_err(|err| {
            MediaError::invalid(format!(
                "entry {index} of the zip archive cannot be read ({}): create the archive again",
                lowercase_first(&err.to_string())
            ))
        })?;
        let name = entry.name().map_err(|_| {
            MediaError::invalid(format!(
                "entry {index} of the zip archive has a name that is not valid text: rename the file"
            ))
        })?;
        let name = name.into_owned();
        check_name(&name)?;
        if entry.enclosed_name().is_none() {
            return Err(entry_error(&name, "is not a safe relative path"));
        }
        match entry.unix_mode().map(|mode| mode & S_IFMT) {
            None | Some(0) | Some(S_IFREG) | Some(S_IFDIR) => {}
            Some(S_IFLNK) => {
                return Err(entry_error(
                    &name,
                    "is a symbolic link: put the image itself in the archive",
                ));
            }
            Some(_) => {
                return Err(entry_error(&name, "is not a regular file"));
            }
        }
        if entry.is_dir() || is_ignored(&name) {
            continue;
        }
        if entry.encrypted() {
            return Err(entry_error(
                &name,
                "is encrypted: create the archive without a password",
            ));
        }
        if !matches!(
            entry.compression(),
            CompressionMethod::Stored | CompressionMethod::Deflated
        ) {
            return Err(entry_error(
                &name,
                &format!(
                    "uses the {} compression method: create the archive with standard deflate compression",
                    entry.compression()
                ),
            ));
        }
        if !has_image_extension(&name) {
            return Err(entry_error(
                &name,
                "is not a jpg or png image: the archive must hold only image frames",
            ));
        }
        if entry.size() > limits.max_entry_bytes {
            return Err(entry_error(
                &name,
                &format!(
                    "is {} bytes, more than the limit of {} bytes per image",
                    entry.size(),
                    limits.max_entry_bytes
                ),
            ));
        }
        total = total.saturating_add(entry.size());
        if total > limits.max_total_bytes {
            return Err(total_error(limits));
        }
        images.push(ImageEntry { index, name });
    }
    if images.is_empty() {
        return Err(MediaError::invalid(
            "the zip archive contains no jpg or png images: put the frames in the archive",
        ));
    }
    images.sort_by(|a, b| natural_cmp(&a.name, &b.name));
    Ok(images)
}

/// Reads an entry whole, enforcing the limits on the bytes that come out of the
/// decompressor rather than on what the headers claim.
pub(crate) fn read_entry<R: Read + Seek>(
    archive: &mut ZipArchive<R>,
    entry: &ImageEntry,
    limits: &ZipLimits,
    total: &mut u64,
) -> Result<Vec<u8>, MediaError> {
    let broken = |err: &dyn std::fmt::Display| {
        entry_error(
            &entry.name,
            &format!(
                "cannot be extracted ({}): create the archive again",
                lowercase_first(&err.to_string())
            ),
        )
    };
    let file = archive.by_index(entry.index).map_err(|err| broken(&err))?;
    let declared = file.size();
    let cap = declared.min(limits.max_entry_bytes);
    let mut data = Vec::with_capacity(cap.min(16 * 1024 * 1024) as usize);
    file.take(cap + 1)
        .read_to_end(&mut data)
        .map_err(|err| broken(&err))?;
    let read = data.len() as u64;
    if read > limits.max_entry_bytes {
        return Err(entry_error(
            &entry.name,
            &format!(
                "holds more than the limit of {} bytes per image",
                limits.max_entry_bytes
            ),
        ));
    }
    if read > declared {
        return Err(entry_error(
            &entry.name,
            "holds more data than its header declares: create the archive again",
        ));
    }
    *total += read;
    if *total > limits.max_total_bytes {
        return Err(total_error(limits));
    }
    Ok(data)
}

fn entry_error(name: &str, problem: &str) -> MediaError {
    MediaError::invalid(format!("the zip entry {name:?} {problem}"))
}

fn total_error(limits: &ZipLimits) -> MediaError {
    MediaError::invalid(format!(
        "the images in the zip archive add up to more than the limit of {} bytes: upload fewer or smaller images",
        limits.max_total_bytes
    ))
}

/// Refuses names that could land outside the extraction folder on any system.
fn check_name(name: &str) -> Result<(), MediaError> {
    let problem = if name.is_empty() {
        Some("has an empty name")
    } else if name.contains('\0') {
        Some("has a nul byte in its name")
    } else if name.contains('\\') {
        Some("has a backslash in its name: create the archive with forward slashes")
    } else if name.starts_with('/') {
        Some("is an absolute path: create the archive from inside the folder of frames")
    } else if name.contains(':') {
        Some("has a drive letter or colon in its name: rename the file")
    } else if name.split('/').any(|part| part == "..") {
        Some(
            "points outside the archive with `..`: create the archive from inside the folder of frames",
        )
    } else {
        None
    };
    match problem {
        Some(problem) => Err(entry_error(name, problem)),
        None => Ok(()),
    }
}

/// Files that archivers add beside the frames: macOS resource forks and dot-files.
fn is_ignored(name: &str) -> bool {
    let mut parts = name
        .split('/')
        .filter(|part| !part.is_empty() && *part != ".");
    let first = parts.clone().next();
    first == Some("__MACOSX") || parts.any(|part| part.starts_with('.'))
}

fn has_image_extension(name: &str) -> bool {
    Path::new(name)
        .extension()
        .and_then(|ext| ext.to_str())
        .is_some_and(|ext| {
            ["jpg", "jpeg", "png"]
                .iter()
                .any(|ok| ext.eq_ignore_ascii_case(ok))
        })
}

/// Orders `frame2.png` before `frame10.png`: runs of digits compare by value.
pub(crate) fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut a_rest, mut b_rest) = (a, b);
    loop {
        match (a_rest.is_empty(), b_rest.is_empty()) {
            (true, true) => return a.cmp(b),
            (true, false) => return Ordering::Less,
            (false, true) => return Ordering::Greater,
            (false, false) => {}
        }
        let (a_run, a_tail) = split_run(a_rest);
        let (b_run, b_tail) = split_run(b_rest);
        let a_digits = a_run.starts_with(|c: char| c.is_ascii_digit());
        let b_digits = b_run.starts_with(|c: char| c.is_ascii_digit());
        let order = if a_digits && b_digits {
            let (a_num, b_num) = (a_run.trim_start_matches('0'), b_run.trim_start_matches('0'));
            a_num.len().cmp(&b_num.len()).then_with(|| a_num.cmp(b_num))
        } else {
            a_run.cmp(b_run)
        };
        if order != Ordering::Equal {
            return order;
        }
        (a_rest, b_rest) = (a_tail, b_tail);
    }
}

/// Splits off the leading run of digits or of non-digits.
fn split_run(s: &str) -> (&str, &str) {
    let digits = s.starts_with(|c: char| c.is_ascii_digit());
    let end = s
        .find(|c: char| c.is_ascii_digit() != digits)
        .unwrap_or(s.len());
    s.split_at(end)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut names = vec![
            "f10.png", "f2.png", "f1.png", "a/f3.png", "f02.png", "F1.png",
        ];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            [
                "F1.png", "a/f3.png", "f1.png", "f02.png", "f2.png", "f10.png"
            ]
        );
    }

    #[test]
    fn unsafe_names_are_refused() {
        for name in [
            "../evil.png",
            "a/../../evil.png",
            "/etc/evil.png",
            "C:/evil.png",
            "c:evil.png",
            "a\\..\\evil.png",
            "a\0.png",
            "",
        ] {
            assert!(check_name(name).is_err(), "{name:?}");
        }
        for name in ["a.png", "frames/001.jpg", "./a.png", "a..b.png"] {
            assert!(check_name(name).is_ok(), "{name:?}");
        }
    }

    #[test]
    fn ignores_archiver_litter() {
        assert!(is_ignored("__MACOSX/._a.png"));
        assert!(is_ignored(".DS_Store"));
        assert!(is_ignored("frames/._001.png"));
        assert!(is_ignored(".hidden/a.png"));
        assert!(!is_ignored("./frames/001.png"));
        assert!(!is_ignored("frames/001.png"));
    }

    #[test]
    fn image_extensions() {
        assert!(has_image_extension("a.JPG"));
        assert!(has_image_extension("x/a.jpeg"));
        assert!(has_image_extension("a.Png"));
        assert!(!has_image_extension("a.gif"));
        assert!(!has_image_extension("png"));
        assert!(!has_image_extension("a.png.txt"));
    }

    /// Small limits, so that a case that passes them cannot make a test slow.
    fn small_limits() -> ZipLimits {
        ZipLimits {
            max_entries: 64,
            max_entry_bytes: 64 * 1024,
            max_total_bytes: 256 * 1024,
        }
    }

    /// Inspects `bytes` as an upload is inspected, then extracts every image entry the scan
    /// accepts: any outcome but a panic or an allocation past the limits is fine.
    fn inspect_and_extract(bytes: Vec<u8>) {
        let limits = small_limits();
        let Ok(mut archive) = ZipArchive::new(std::io::Cursor::new(bytes)) else {
            return;
        };
        let Ok(entries) = scan(&archive, &limits) else {
            return;
        };
        let mut total = 0;
        for entry in &entries {
            if let Ok(data) = read_entry(&mut archive, entry, &limits, &mut total) {
                assert!(data.len() as u64 <= limits.max_entry_bytes);
            }
        }
        assert!(total <= limits.max_total_bytes);
    }

    fn real_zip(files: &[(String, Vec<u8>, bool)]) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        let mut writer = zip::ZipWriter::new(&mut out);
        for (name, data, deflate) in files {
            let method = if *deflate {
                CompressionMethod::Deflated
            } else {
                CompressionMethod::Stored
            };
            let options = zip::write::SimpleFileOptions::default().compression_method(method);
            if writer.start_file(name.as_str(), options).is_ok() {
                let _ = std::io::Write::write_all(&mut writer, data);
            }
        }
        let _ = writer.finish();
        out.into_inner()
    }

    proptest::proptest! {
        /// Any bytes: refused or inspected, never a panic.
        #[test]
        fn any_bytes_inspect_or_fail_cleanly(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..4096)) {
            inspect_and_extract(bytes);
        }

        /// A real archive of frames with some of its bytes overwritten: headers, sizes, offsets
        /// and compressed streams all see hostile values.
        #[test]
        fn damaged_real_archives_inspect_or_fail_cleanly(
            files in proptest::collection::vec(
                ("[a-z./]{1,12}(png|jpg|txt)", proptest::collection::vec(proptest::num::u8::ANY, 0..2048), proptest::bool::ANY),
                1..6,
            ),
            damage in proptest::collection::vec((proptest::num::usize::ANY, proptest::num::u8::ANY), 0..16),
        ) {
            let mut bytes = real_zip(&files);
            let len = bytes.len();
            for (at, value) in damage {
                if len > 0 {
                    bytes[at % len] = value;
                }
            }
            inspect_and_extract(bytes);
        }
    }
}
