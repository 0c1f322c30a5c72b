mod common;

use std::fs;

use autorecon_media::{MediaError, ProbeLimits, check_tools, probe_video};
use common::video;

fn invalid_message(result: Result<autorecon_media::VideoInfo, MediaError>) -> String {
    match result {
        Err(err @ MediaError::Invalid(_)) => {
            assert!(err.is_user_error());
            let message = err.to_string();
            assert!(!message.ends_with('.'), "{message}");
            assert!(!message.contains("/tmp"), "message leaks a path: {message}");
            message
        }
        other => panic!("expected invalid input, got {other:?}"),
    }
}

#[test]
fn tools_are_installed() {
    check_tools().unwrap();
}

#[test]
fn probes_mp4() {
    let dir = tempfile::tempdir().unwrap();
    let path = video(dir.path(), "a.mp4", "testsrc2=s=64x48:r=25:d=2", &[]);
    let info = probe_video(&path, &ProbeLimits::default()).unwrap();
    assert_eq!(info.container, "mp4");
    assert_eq!(info.codec, "h264");
    assert_eq!((info.width, info.height), (64, 48));
    assert_eq!(info.frame_count, 50);
    assert!((info.fps - 25.0).abs() < 1e-9);
    assert!((info.duration_s - 2.0).abs() < 0.1);
}

#[test]
fn probes_mkv() {
    let dir = tempfile::tempdir().unwrap();
    let path = video(dir.path(), "a.mkv", "testsrc2=s=160x120:r=10:d=1", &[]);
    let info = probe_video(&path, &ProbeLimits::default()).unwrap();
    assert_eq!(info.container, "matroska");
    assert_eq!((info.width, info.height), (160, 120));
    assert_eq!(info.frame_count, 10);
}

#[test]
fn rotated_video_reports_display_size() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::rotated(dir.path(), "testsrc2=s=64x48:r=10:d=1");
    let info = probe_video(&path, &ProbeLimits::default()).unwrap();
    assert_eq!((info.width, info.height), (48, 64));
}

#[test]
fn random_bytes_are_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("noise.mp4");
    let bytes: Vec<u8> = (0..20_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    fs::write(&path, bytes).unwrap();
    let message = invalid_message(probe_video(&path, &ProbeLimits::default()));
    assert!(
        message.contains("not a video") || message.contains("damaged"),
        "{message}"
    );
}

#[test]
fn empty_file_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.mp4");
    fs::write(&path, b"").unwrap();
    invalid_message(probe_video(&path, &ProbeLimits::default()));
}

#[test]
fn truncated_mp4_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    for (name, extra) in [
        ("end.mp4", &[][..]),
        ("fast.mp4", &["-movflags", "+faststart"][..]),
    ] {
        let path = video(dir.path(), name, "testsrc2=s=160x120:r=25:d=2", extra);
        let bytes = fs::read(&path).unwrap();
        let cut = dir.path().join(format!("cut-{name}"));
        fs::write(&cut, &bytes[..bytes.len() * 2 / 5]).unwrap();
        invalid_message(probe_video(&cut, &ProbeLimits::default()));
    }
}

#[test]
fn playlists_are_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let real = video(dir.path(), "a.mp4", "testsrc2=s=64x48:r=25:d=1", &[]);
    let concat = dir.path().join("list.mp4");
    fs::write(
        &concat,
        format!("ffconcat version 1.0\nfile '{}'\n", real.display()),
    )
    .unwrap();
    let message = invalid_message(probe_video(&concat, &ProbeLimits::default()));
    assert!(message.contains("playlist"), "{message}");

    let hls = dir.path().join("list.m3u8");
    fs::write(
        &hls,
        format!(
            "#EXTM3U\n#EXT-X-TARGETDURATION:1\n#EXTINF:1.0,\n{}\n#EXT-X-ENDLIST\n",
            real.display()
        ),
    )
    .unwrap();
    invalid_message(probe_video(&hls, &ProbeLimits::default()));
}

#[test]
fn image_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frame.png");
    fs::write(&path, common::png(&common::checker(32, 24, 10, 100))).unwrap();
    let message = invalid_message(probe_video(&path, &ProbeLimits::default()));
    assert!(message.contains("image"), "{message}");
}

#[test]
fn audio_only_is_invalid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sound.mp4");
    common::ffmpeg(&[
        "-f",
        "lavfi",
        "-i",
        "sine=d=0.5",
        "-c:a",
        "aac",
        path.to_str().unwrap(),
    ]);
    let message = invalid_message(probe_video(&path, &ProbeLimits::default()));
    assert!(message.contains("no video stream"), "{message}");
}

#[test]
fn limits_are_enforced() {
    let dir = tempfile::tempdir().unwrap();
    let path = video(dir.path(), "a.mp4", "testsrc2=s=160x120:r=25:d=2", &[]);
    let long = ProbeLimits {
        max_duration_s: 1.0,
        ..ProbeLimits::default()
    };
    let message = invalid_message(probe_video(&path, &long));
    assert!(message.contains("longer than the limit"), "{message}");
    let wide = ProbeLimits {
        max_width: 100,
        ..ProbeLimits::default()
    };
    let message = invalid_message(probe_video(&path, &wide));
    assert!(message.contains("160x120"), "{message}");
    let many = ProbeLimits {
        max_frames: 10,
        ..ProbeLimits::default()
    };
    invalid_message(probe_video(&path, &many));
}

#[test]
fn a_thumbnail_sized_video_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = video(dir.path(), "tiny.mp4", "color=c=gray:s=2x2:r=10:d=1", &[]);
    let message = invalid_message(probe_video(&path, &ProbeLimits::default()));
    assert!(
        message.contains("2x2") && message.contains("16 pixels"),
        "{message}"
    );
}

#[test]
fn missing_file_is_not_a_user_error() {
    let err = probe_video("/nonexistent/a.mp4".as_ref(), &ProbeLimits::default()).unwrap_err();
    assert!(matches!(err, MediaError::Io(_)), "{err:?}");
    assert!(!err.is_user_error());
}
