mod common;

use std::fs;
use std::path::Path;
use std::time::Duration;

use autorecon_media::{
    IngestOptions, IngestReport, MediaError, NoProgress, ZipLimits, ingest_images_zip,
    ingest_images_zip_with_limits, ingest_video,
};
use common::{Entry, Recorder, checker, png, processes_mentioning, video, zip};

fn assert_output(out: &Path, report: &IngestReport) {
    let digits = if report.frames.len() > 1000 { 4 } else { 3 };
    let written: IngestReport =
        serde_json::from_slice(&fs::read(out.join("ingest.json")).unwrap()).unwrap();
    assert_eq!(written.frames.len(), report.frames.len());
    let mut names: Vec<String> = fs::read_dir(out.join("images"))
        .unwrap()
        .map(|e| format!("images/{}", e.unwrap().file_name().to_string_lossy()))
        .collect();
    names.sort();
    let expected: Vec<String> = report.frames.iter().map(|f| f.file.clone()).collect();
    assert_eq!(names, expected);
    for (i, frame) in report.frames.iter().enumerate() {
        assert_eq!(frame.index, i);
        assert_eq!(frame.file, format!("images/{i:0digits$}.png"));
        let image = image::open(out.join(&frame.file)).unwrap();
        assert_eq!(
            (image.width(), image.height()),
            (report.width, report.height)
        );
    }
    assert!(!out.join(".ingest-staging").exists());
}

fn assert_no_output(out: &Path) {
    assert!(!out.join("images").exists());
    assert!(!out.join("ingest.json").exists());
    assert!(!out.join(".ingest-staging").exists());
}

#[test]
fn short_clip_keeps_every_frame() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(dir.path(), "a.mp4", "testsrc2=s=320x240:r=25:d=1", &[]);
    let out = dir.path().join("out");
    let opts = IngestOptions {
        max_pixels: 160 * 120,
        ..IngestOptions::default()
    };
    let mut progress = Recorder::default();
    let report = ingest_video(&input, &out, &opts, &mut progress).unwrap();
    assert_eq!(report.source_kind, "video");
    assert_eq!((report.source_width, report.source_height), (320, 240));
    assert_eq!((report.width, report.height), (160, 120));
    assert_eq!(report.source_frame_count, 25);
    let sources: Vec<u64> = report.frames.iter().map(|f| f.source_index).collect();
    assert_eq!(sources, (0..25).collect::<Vec<_>>());
    assert!(
        report
            .frames
            .iter()
            .all(|f| f.sharpness > 0.0 && f.source_name.is_none())
    );
    assert_eq!(report.video.as_ref().unwrap().frame_count, 25);
    assert_output(&out, &report);
    progress.assert_complete();
}

#[test]
fn long_clip_keeps_sharpest_of_each_bin() {
    let dir = tempfile::tempdir().unwrap();
    // Every frame but those with n % 4 == 2 is blurred.
    let input = video(
        dir.path(),
        "blur.mp4",
        "testsrc2=s=160x120:r=25:d=3.2,gblur=sigma=3:enable='not(eq(mod(n\\,4)\\,2))'",
        &[],
    );
    let all = ingest_video(
        &input,
        &dir.path().join("all"),
        &IngestOptions {
            max_frames: 1000,
            ..IngestOptions::default()
        },
        &mut NoProgress,
    )
    .unwrap();
    assert_eq!(all.frames.len(), 80);
    let sharpness: Vec<f64> = all.frames.iter().map(|f| f.sharpness).collect();

    let out = dir.path().join("ten");
    let opts = IngestOptions {
        max_frames: 10,
        ..IngestOptions::default()
    };
    let report = ingest_video(&input, &out, &opts, &mut NoProgress).unwrap();
    assert_eq!(report.source_frame_count, 80);
    assert_eq!(report.frames.len(), 10);
    for (bin, frame) in report.frames.iter().enumerate() {
        let k = frame.source_index as usize;
        let range = bin * 8..(bin + 1) * 8;
        assert!(range.contains(&k), "frame {k} outside bin {range:?}");
        let best = range.clone().map(|i| sharpness[i]).fold(f64::MIN, f64::max);
        assert_eq!(frame.sharpness, best, "bin {range:?} chose {k}");
        assert_eq!(sharpness[k], frame.sharpness);
        assert_eq!(k % 4, 2, "chose blurred frame {k}");
    }
    assert_output(&out, &report);
}

/// Exercises a `select` expression far longer than ffmpeg parses in one flat sum, and
/// four-digit file names.
#[test]
fn many_chosen_frames() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(dir.path(), "many.mp4", "testsrc2=s=32x24:r=100:d=12", &[]);
    let out = dir.path().join("out");
    let opts = IngestOptions {
        max_frames: 1001,
        ..IngestOptions::default()
    };
    let report = ingest_video(&input, &out, &opts, &mut NoProgress).unwrap();
    assert_eq!(report.source_frame_count, 1200);
    assert_eq!(report.frames.len(), 1001);
    assert_eq!(report.frames[1000].file, "images/1000.png");
    assert_output(&out, &report);
}

/// Frame n has grey level 5n + 16 at its top-left pixel, and frames with n % 3 == 1 carry a
/// fine checkerboard, of more contrast in later frames, that makes the last of them in each
/// bin the sharpest.
#[test]
fn chosen_frames_are_the_decoded_frames_they_claim() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(
        dir.path(),
        "numbered.mp4",
        "nullsrc=s=64x48:r=20:d=2,geq=lum='N*5+16+if(eq(mod(N\\,3)\\,1)\\,(4+N)*mod(X+Y\\,2)\\,0)':cb=128:cr=128",
        &["-qp", "0"],
    );
    let out = dir.path().join("out");
    let opts = IngestOptions {
        max_frames: 8,
        ..IngestOptions::default()
    };
    let report = ingest_video(&input, &out, &opts, &mut NoProgress).unwrap();
    let sources: Vec<u64> = report.frames.iter().map(|f| f.source_index).collect();
    assert_eq!(sources, [4, 7, 13, 19, 22, 28, 34, 37]);
    for frame in &report.frames {
        let image = image::open(out.join(&frame.file)).unwrap().into_rgb8();
        let luma = 5.0 * frame.source_index as f64;
        let expected = luma * 255.0 / 219.0;
        let got = f64::from(image.get_pixel(0, 0)[0]);
        assert!(
            (got - expected).abs() <= 2.0,
            "frame {} has level {got}, expected {expected}",
            frame.source_index
        );
    }
}

#[test]
fn too_few_frames_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(dir.path(), "short.mp4", "testsrc2=s=64x48:r=10:d=0.2", &[]);
    let out = dir.path().join("out");
    let err = ingest_video(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap_err();
    assert!(
        matches!(
            err,
            MediaError::TooFewFrames {
                found: 2,
                needed: 3
            }
        ),
        "{err:?}"
    );
    assert!(err.is_user_error());
    assert_no_output(&out);
}

#[test]
fn cancel_kills_ffmpeg() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(dir.path(), "long.mp4", "testsrc2=s=160x120:r=25:d=12", &[]);
    let out = dir.path().join("out");
    let mut progress = Recorder {
        cancel_after: Some(5),
        ..Recorder::default()
    };
    let err = ingest_video(&input, &out, &IngestOptions::default(), &mut progress).unwrap_err();
    assert!(matches!(err, MediaError::Canceled), "{err:?}");
    assert!(!err.is_user_error());
    let left = processes_mentioning(input.to_str().unwrap());
    assert!(left.is_empty(), "still running: {left:?}");
    assert_no_output(&out);
}

#[test]
fn timeout_kills_ffmpeg() {
    let dir = tempfile::tempdir().unwrap();
    let input = video(dir.path(), "t.mp4", "testsrc2=s=160x120:r=25:d=4", &[]);
    let out = dir.path().join("out");
    let opts = IngestOptions {
        timeout: Duration::ZERO,
        ..IngestOptions::default()
    };
    let err = ingest_video(&input, &out, &opts, &mut NoProgress).unwrap_err();
    assert!(
        matches!(err, MediaError::Timeout { tool: "ffmpeg", .. }),
        "{err:?}"
    );
    assert!(processes_mentioning(input.to_str().unwrap()).is_empty());
    assert_no_output(&out);
}

#[test]
fn rotated_video_decodes_upright() {
    let dir = tempfile::tempdir().unwrap();
    let input = common::rotated(dir.path(), "testsrc2=s=64x48:r=10:d=0.5");
    let out = dir.path().join("out");
    let report = ingest_video(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap();
    assert_eq!((report.width, report.height), (48, 64));
    assert_eq!(report.frames.len(), 5);
    assert_output(&out, &report);
}

#[test]
fn rerun_replaces_earlier_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let first = video(dir.path(), "a.mp4", "testsrc2=s=64x48:r=10:d=2", &[]);
    ingest_video(&first, &out, &IngestOptions::default(), &mut NoProgress).unwrap();
    let second = video(dir.path(), "b.mp4", "testsrc2=s=64x48:r=10:d=0.5", &[]);
    let report = ingest_video(&second, &out, &IngestOptions::default(), &mut NoProgress).unwrap();
    assert_eq!(report.frames.len(), 5);
    assert_output(&out, &report);
}

#[test]
fn invalid_video_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("x.mp4");
    fs::write(&input, b"not a video").unwrap();
    let out = dir.path().join("out");
    let err = ingest_video(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap_err();
    assert!(err.is_user_error(), "{err:?}");
    assert_no_output(&out);
}

#[test]
fn zip_keeps_all_images_in_natural_order() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let names = ["f10.png", "f2.jpg", "f1.png", "f3.png"];
    let entries: Vec<Entry<'_>> = names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let image = checker(400, 300, 10 * i as u8, 100);
            let data = if name.ends_with(".jpg") {
                let mut out = std::io::Cursor::new(Vec::new());
                image.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
                out.into_inner()
            } else {
                png(&image)
            };
            Entry::File(name, data)
        })
        .collect();
    zip(&input, &entries);
    let out = dir.path().join("out");
    let opts = IngestOptions {
        max_pixels: 200 * 150,
        ..IngestOptions::default()
    };
    let mut progress = Recorder::default();
    let report = ingest_images_zip(&input, &out, &opts, &mut progress).unwrap();
    assert_eq!(report.source_kind, "images");
    assert_eq!((report.source_width, report.source_height), (400, 300));
    assert_eq!((report.width, report.height), (200, 150));
    assert_eq!(report.source_frame_count, 4);
    let order: Vec<&str> = report
        .frames
        .iter()
        .map(|f| f.source_name.as_deref().unwrap())
        .collect();
    assert_eq!(order, ["f1.png", "f2.jpg", "f3.png", "f10.png"]);
    let sources: Vec<u64> = report.frames.iter().map(|f| f.source_index).collect();
    assert_eq!(sources, [0, 1, 2, 3]);
    assert!(report.video.is_none());
    assert_output(&out, &report);
    progress.assert_complete();
}

#[test]
fn zip_keeps_sharpest_of_each_bin() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let contrast = [10u8, 90, 30, 20, 200, 50, 60, 70, 5, 80, 40, 120];
    let names: Vec<String> = (0..contrast.len()).map(|i| format!("{i:02}.png")).collect();
    let entries: Vec<Entry<'_>> = names
        .iter()
        .zip(contrast)
        .map(|(name, c)| Entry::File(name, png(&checker(32, 24, 0, c))))
        .collect();
    zip(&input, &entries);
    let out = dir.path().join("out");
    let opts = IngestOptions {
        max_frames: 4,
        ..IngestOptions::default()
    };
    let report = ingest_images_zip(&input, &out, &opts, &mut NoProgress).unwrap();
    let sources: Vec<u64> = report.frames.iter().map(|f| f.source_index).collect();
    assert_eq!(sources, [1, 4, 7, 11]);
    assert_eq!(report.frames[1].source_name.as_deref(), Some("04.png"));
    assert_output(&out, &report);
}

#[test]
fn zip_with_mixed_sizes_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    zip(
        &input,
        &[
            Entry::File("a.png", png(&checker(32, 24, 0, 50))),
            Entry::File("b.png", png(&checker(32, 24, 0, 50))),
            Entry::File("c.png", png(&checker(24, 32, 0, 50))),
        ],
    );
    let out = dir.path().join("out");
    let err =
        ingest_images_zip(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap_err();
    let message = err.to_string();
    assert!(err.is_user_error(), "{err:?}");
    assert!(
        message.contains("32x24") && message.contains("24x32"),
        "{message}"
    );
    assert!(message.contains("\"c.png\""), "{message}");
    assert_no_output(&out);
}

#[test]
fn zip_with_too_few_images() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    zip(&input, &[Entry::File("a.png", png(&checker(8, 8, 0, 50)))]);
    let err = ingest_images_zip(
        &input,
        &dir.path().join("out"),
        &IngestOptions::default(),
        &mut NoProgress,
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            MediaError::TooFewFrames {
                found: 1,
                needed: 3
            }
        ),
        "{err:?}"
    );
}

#[test]
fn zip_of_thumbnails_is_refused_naming_one() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let tiny = png(&checker(8, 8, 0, 50));
    zip(
        &input,
        &[
            Entry::File("a.png", tiny.clone()),
            Entry::File("b.png", tiny.clone()),
            Entry::File("c.png", tiny),
        ],
    );
    let out = dir.path().join("out");
    let err =
        ingest_images_zip(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap_err();
    let message = err.to_string();
    assert!(
        err.is_user_error() && message.contains("8x8") && message.contains("16 pixels"),
        "{message}"
    );
    assert_no_output(&out);
}

#[test]
fn zip_with_undecodable_image() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let good = png(&checker(32, 32, 0, 50));
    zip(
        &input,
        &[
            Entry::File("a.png", good.clone()),
            Entry::File("b.png", good),
            Entry::File("c.png", b"not really a png".to_vec()),
        ],
    );
    let out = dir.path().join("out");
    let err =
        ingest_images_zip(&input, &out, &IngestOptions::default(), &mut NoProgress).unwrap_err();
    assert!(
        err.is_user_error() && err.to_string().contains("\"c.png\""),
        "{err}"
    );
    assert_no_output(&out);
}

/// An archive whose central directory understates an entry's size is stopped by the bytes
/// actually read, not by the header.
#[test]
fn zip_real_bytes_are_limited() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let frame = png(&checker(64, 48, 0, 50));
    let mut writer = zip::ZipWriter::new(fs::File::create(&input).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for name in ["a.png", "b.png", "c.png"] {
        writer.start_file(name, stored).unwrap();
        std::io::Write::write_all(&mut writer, &frame).unwrap();
    }
    writer.finish().unwrap();
    let mut bytes = fs::read(&input).unwrap();
    let central: Vec<usize> = bytes
        .windows(4)
        .enumerate()
        .filter(|(_, w)| *w == [0x50, 0x4b, 0x01, 0x02])
        .map(|(i, _)| i)
        .collect();
    assert_eq!(central.len(), 3);
    for at in central {
        bytes[at + 24..at + 28].copy_from_slice(&100u32.to_le_bytes());
    }
    fs::write(&input, bytes).unwrap();

    let limits = ZipLimits {
        max_entry_bytes: 1000,
        ..ZipLimits::default()
    };
    assert!(frame.len() > 1000);
    autorecon_media::inspect_zip(&input, &limits).unwrap();
    let out = dir.path().join("out");
    let err = ingest_images_zip_with_limits(
        &input,
        &out,
        &IngestOptions::default(),
        &limits,
        &mut NoProgress,
    )
    .unwrap_err();
    assert_eq!(
        err.to_string(),
        "the zip entry \"a.png\" cannot be extracted (file is larger than its declared uncompressed size): create the archive again"
    );
    assert_no_output(&out);
}

#[test]
fn zip_cancel() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frames.zip");
    let frame = png(&checker(16, 16, 0, 50));
    let names: Vec<String> = (0..10).map(|i| format!("{i}.png")).collect();
    let entries: Vec<Entry<'_>> = names
        .iter()
        .map(|n| Entry::File(n, frame.clone()))
        .collect();
    zip(&input, &entries);
    let out = dir.path().join("out");
    let mut progress = Recorder {
        cancel_after: Some(3),
        ..Recorder::default()
    };
    let err =
        ingest_images_zip(&input, &out, &IngestOptions::default(), &mut progress).unwrap_err();
    assert!(matches!(err, MediaError::Canceled), "{err:?}");
    assert_no_output(&out);
}
