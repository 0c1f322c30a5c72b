//! Behaviour of the artifact store on the in-memory and the local filesystem backends.

use std::path::Path;

use autorecon_artifacts::{ArtifactError, ArtifactStore, MULTIPART_THRESHOLD, validate_key};
use bytes::Bytes;
use futures::TryStreamExt;
use tempfile::TempDir;

/// Deterministic pseudo-random bytes.
fn pattern(len: usize, seed: u64) -> Vec<u8> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
        .collect()
}

/// An in-memory store and a store in a fresh temporary directory.
fn stores() -> (TempDir, Vec<ArtifactStore>) {
    let dir = tempfile::tempdir().unwrap();
    let local = ArtifactStore::local(&dir.path().join("store")).unwrap();
    (dir, vec![ArtifactStore::in_memory(), local])
}

async fn collect(store: &ArtifactStore, key: &str, range: Option<std::ops::Range<u64>>) -> Vec<u8> {
    let (_, stream) = store.get_stream(key, range).await.unwrap();
    let chunks: Vec<Bytes> = stream.try_collect().await.unwrap();
    chunks.concat()
}

fn keys(objects: &[autorecon_artifacts::ObjectInfo]) -> Vec<&str> {
    objects.iter().map(|o| o.key.as_str()).collect()
}

#[tokio::test]
async fn put_get_head_list_delete() {
    let (_dir, stores) = stores();
    for store in stores {
        let what = store.describe();
        store
            .put_bytes("jobs/a/input/video.mp4", Bytes::from_static(b"video"))
            .await
            .unwrap();
        store
            .put_bytes(
                "jobs/a/stages/ingest/images/000.png",
                Bytes::from_static(b"png0"),
            )
            .await
            .unwrap();
        store
            .put_bytes("jobs/ab/other", Bytes::from_static(b"x"))
            .await
            .unwrap();
        assert!(!store.can_presign(), "{what}");
        let presigned = store
            .presigned_get(
                "jobs/ab/other",
                std::time::Duration::from_secs(60),
                "text/plain",
                "inline",
            )
            .await
            .unwrap();
        assert_eq!(presigned, None, "only s3 presigns: {what}");

        assert_eq!(
            store.get_bytes("jobs/a/input/video.mp4").await.unwrap(),
            &b"video"[..],
            "{what}"
        );
        let info = store.head("jobs/a/input/video.mp4").await.unwrap().unwrap();
        assert_eq!(info.key, "jobs/a/input/video.mp4");
        assert_eq!(info.size, 5);
        assert!(info.last_modified > 1_600_000_000_000, "{what}: {info:?}");
        assert_eq!(store.head("jobs/a/missing").await.unwrap(), None);

        // Overwrite replaces.
        store
            .put_bytes("jobs/a/input/video.mp4", Bytes::from_static(b"video2"))
            .await
            .unwrap();
        assert_eq!(
            store.get_bytes("jobs/a/input/video.mp4").await.unwrap(),
            &b"video2"[..]
        );

        // Prefixes match whole segments; listing is sorted and recursive.
        let listed = store.list("jobs/a").await.unwrap();
        assert_eq!(
            keys(&listed),
            [
                "jobs/a/input/video.mp4",
                "jobs/a/stages/ingest/images/000.png"
            ],
            "{what}"
        );
        assert_eq!(keys(&store.list("jobs/a/").await.unwrap()), keys(&listed));
        assert_eq!(store.list("").await.unwrap().len(), 3);
        assert!(store.list("nothing/here").await.unwrap().is_empty());

        store.delete("jobs/a/input/video.mp4").await.unwrap();
        store.delete("jobs/a/input/video.mp4").await.unwrap(); // missing is fine
        assert_eq!(store.head("jobs/a/input/video.mp4").await.unwrap(), None);

        assert_eq!(store.delete_prefix("jobs/a").await.unwrap(), 1, "{what}");
        assert_eq!(store.delete_prefix("jobs/a").await.unwrap(), 0);
        assert_eq!(keys(&store.list("").await.unwrap()), ["jobs/ab/other"]);
        assert!(matches!(
            store.delete_prefix("").await,
            Err(ArtifactError::InvalidKey(_))
        ));

        // Writing again under a prefix whose directories were cleaned up works.
        store
            .put_bytes("jobs/a/input/video.mp4", Bytes::from_static(b"again"))
            .await
            .unwrap();
        assert_eq!(store.list("jobs/a").await.unwrap().len(), 1);
    }
}

#[tokio::test]
async fn not_found_is_mapped() {
    let (dir, stores) = stores();
    for store in stores {
        let missing = "jobs/x/none.bin";
        let err = store.get_bytes(missing).await.unwrap_err();
        assert!(
            matches!(&err, ArtifactError::NotFound(k) if k == missing),
            "{err:?}"
        );
        assert!(err.is_not_found());
        assert_eq!(err.to_string(), "artifact not found: jobs/x/none.bin");
        let err = store.get_stream(missing, None).await.err().unwrap();
        assert!(err.is_not_found(), "{err:?}");
        let err = store.get_stream(missing, Some(0..4)).await.err().unwrap();
        assert!(err.is_not_found(), "{err:?}");
        let err = store
            .download_to(missing, &dir.path().join("out.bin"))
            .await
            .unwrap_err();
        assert!(err.is_not_found(), "{err:?}");
        assert!(!dir.path().join("out.bin").exists());
        // Invalid keys are refused before reaching the backend.
        assert!(matches!(
            store.get_bytes("../etc/passwd").await,
            Err(ArtifactError::InvalidKey(_))
        ));
    }
}

#[tokio::test]
async fn range_reads() {
    let (_dir, stores) = stores();
    let data = pattern(1_000_000, 7);
    for store in stores {
        store
            .put_bytes("obj.bin", Bytes::from(data.clone()))
            .await
            .unwrap();
        let n = data.len() as u64;
        for range in [0..1, 0..100, 12_345..600_001, n - 10..n, 0..n, 999_999..n] {
            let (info, stream) = store
                .get_stream("obj.bin", Some(range.clone()))
                .await
                .unwrap();
            assert_eq!(info.size, n, "size is the whole object's");
            let got: Vec<Bytes> = stream.try_collect().await.unwrap();
            let got = got.concat();
            assert_eq!(
                got,
                &data[range.start as usize..range.end as usize],
                "{} {range:?}",
                store.describe()
            );
        }
        assert_eq!(collect(&store, "obj.bin", None).await, data);
        // The end is clamped; empty and past-the-end ranges read as empty.
        assert_eq!(
            collect(&store, "obj.bin", Some(n - 5..n + 100)).await,
            &data[(n - 5) as usize..]
        );
        assert!(collect(&store, "obj.bin", Some(10..10)).await.is_empty());
        assert!(collect(&store, "obj.bin", Some(n..n + 10)).await.is_empty());
        assert!(
            collect(&store, "obj.bin", Some(n + 5..n + 10))
                .await
                .is_empty()
        );
    }
}

#[tokio::test]
async fn put_file_small_and_large() {
    let (dir, stores) = stores();
    let small = dir.path().join("small.bin");
    let small_data = pattern(100_000, 1);
    std::fs::write(&small, &small_data).unwrap();
    let empty = dir.path().join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    // Above the threshold, so a multipart upload of several parts.
    let large = dir.path().join("large.bin");
    let large_data = pattern(MULTIPART_THRESHOLD as usize + 5 * 1024 * 1024 + 321, 2);
    std::fs::write(&large, &large_data).unwrap();
    for store in stores {
        assert_eq!(
            store.put_file("f/small.bin", &small).await.unwrap(),
            100_000
        );
        assert_eq!(store.get_bytes("f/small.bin").await.unwrap(), small_data);
        assert_eq!(store.put_file("f/empty.bin", &empty).await.unwrap(), 0);
        assert!(store.get_bytes("f/empty.bin").await.unwrap().is_empty());

        let size = store.put_file("f/large.bin", &large).await.unwrap();
        assert_eq!(size, large_data.len() as u64);
        let got = store.get_bytes("f/large.bin").await.unwrap();
        assert!(
            got == large_data,
            "{}: large content differs",
            store.describe()
        );
        assert_eq!(
            store.head("f/large.bin").await.unwrap().unwrap().size,
            large_data.len() as u64
        );
        // The source is left alone.
        assert!(large.exists());

        let err = store
            .put_file("f/none.bin", &dir.path().join("does-not-exist"))
            .await
            .unwrap_err();
        assert!(matches!(err, ArtifactError::Io(_)), "{err:?}");
        assert!(err.to_string().contains("does-not-exist"), "{err}");
        assert_eq!(store.head("f/none.bin").await.unwrap(), None);
    }
}

#[tokio::test]
async fn adopt_file_moves_the_file() {
    let (dir, stores) = stores();
    for (i, store) in stores.into_iter().enumerate() {
        let upload = dir.path().join(format!("upload-{i}.tmp"));
        let data = pattern(3 * 1024 * 1024 + 17, 3);
        std::fs::write(&upload, &data).unwrap();
        let size = store
            .adopt_file("jobs/j/input/video.mp4", &upload)
            .await
            .unwrap();
        assert_eq!(size, data.len() as u64);
        assert!(!upload.exists(), "{}: the source is gone", store.describe());
        assert!(store.get_bytes("jobs/j/input/video.mp4").await.unwrap() == data);
        assert_eq!(store.list("jobs/j").await.unwrap().len(), 1);

        // Adopting over an existing object replaces it.
        std::fs::write(&upload, b"second").unwrap();
        store
            .adopt_file("jobs/j/input/video.mp4", &upload)
            .await
            .unwrap();
        assert_eq!(
            store.get_bytes("jobs/j/input/video.mp4").await.unwrap(),
            &b"second"[..]
        );
        assert!(!upload.exists());

        // A directory is refused.
        assert!(store.adopt_file("jobs/j/dir", dir.path()).await.is_err());
    }
}

#[tokio::test]
async fn adopt_file_is_a_rename_on_the_local_backend() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let store = ArtifactStore::local(&root).unwrap();
    let upload = dir.path().join("upload.tmp");
    std::fs::write(&upload, b"payload").unwrap();
    #[cfg(unix)]
    let inode = {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(&upload).unwrap().ino()
    };
    store
        .adopt_file("jobs/j/input/v.mp4", &upload)
        .await
        .unwrap();
    let object = root.join("jobs/j/input/v.mp4");
    assert_eq!(std::fs::read(&object).unwrap(), b"payload");
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        assert_eq!(
            std::fs::metadata(&object).unwrap().ino(),
            inode,
            "renamed, not copied"
        );
    }
}

#[tokio::test]
async fn put_dir_and_download_prefix_round_trip() {
    let (dir, stores) = stores();
    let src = dir.path().join("stage");
    let files: [(&str, Vec<u8>); 5] = [
        ("cameras.json", b"{}".to_vec()),
        ("report.json", b"{\"ok\":true}".to_vec()),
        ("images/000.png", pattern(50_000, 4)),
        ("images/001.png", pattern(60_000, 5)),
        ("sparse/0/points3D.bin", pattern(10, 6)),
    ];
    for (name, data) in &files {
        let path = src.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, data).unwrap();
    }
    std::fs::create_dir_all(src.join("empty/dir")).unwrap();
    for (i, store) in stores.into_iter().enumerate() {
        let written = store.put_dir("jobs/j/stages/sfm", &src).await.unwrap();
        let mut expected: Vec<String> = files
            .iter()
            .map(|(name, _)| format!("jobs/j/stages/sfm/{name}"))
            .collect();
        expected.sort();
        assert_eq!(keys(&written), expected);
        let png = written
            .iter()
            .find(|o| o.key.ends_with("images/000.png"))
            .unwrap();
        assert_eq!(png.size, 50_000);
        assert_eq!(
            keys(&store.list("jobs/j/stages/sfm").await.unwrap()),
            expected
        );

        let out = dir.path().join(format!("out-{i}"));
        let count = store
            .download_prefix("jobs/j/stages/sfm", &out)
            .await
            .unwrap();
        assert_eq!(count, files.len());
        for (name, data) in &files {
            assert_eq!(&std::fs::read(out.join(name)).unwrap(), data, "{name}");
        }
        assert_no_temp_files(&out);

        // An empty prefix puts the files at the root.
        let written = store.put_dir("", &src.join("images")).await.unwrap();
        assert_eq!(keys(&written), ["000.png", "001.png"]);
    }
}

fn assert_no_temp_files(dir: &Path) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name().to_string_lossy().into_owned();
        assert!(
            !name.ends_with(".part") && !name.contains('#'),
            "left over: {name}"
        );
        if entry.file_type().unwrap().is_dir() {
            assert_no_temp_files(&entry.path());
        }
    }
}

#[tokio::test]
async fn download_to_replaces_the_target() {
    let (dir, stores) = stores();
    for store in stores {
        let data = pattern(700_000, 8);
        store
            .put_bytes("result/mesh.ply", Bytes::from(data.clone()))
            .await
            .unwrap();
        let target = dir.path().join("nested/dir/mesh.ply");
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::write(&target, b"old").unwrap();
        let size = store.download_to("result/mesh.ply", &target).await.unwrap();
        assert_eq!(size, data.len() as u64);
        assert_eq!(std::fs::read(&target).unwrap(), data);
        assert_no_temp_files(dir.path());
    }
}

#[tokio::test]
async fn local_backend_is_atomic_and_tidy() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let store = ArtifactStore::local(&root).unwrap();
    assert_eq!(
        store.describe(),
        format!("file://{}", root.canonicalize().unwrap().display())
    );

    // Concurrent readers only ever see a whole version of an object being overwritten.
    let versions: Vec<Bytes> = (0..4)
        .map(|i| Bytes::from(pattern(512 * 1024, i)))
        .collect();
    store
        .put_bytes("hot/obj", versions[0].clone())
        .await
        .unwrap();
    let writer = {
        let store = store.clone();
        let versions = versions.clone();
        tokio::spawn(async move {
            for round in 0..40 {
                store
                    .put_bytes("hot/obj", versions[round % versions.len()].clone())
                    .await
                    .unwrap();
            }
        })
    };
    for _ in 0..40 {
        let got = store.get_bytes("hot/obj").await.unwrap();
        assert!(versions.contains(&got), "a reader saw a partial object");
    }
    writer.await.unwrap();
    assert_eq!(keys(&store.list("").await.unwrap()), ["hot/obj"]);

    // Deleting removes emptied directories; stray empty directories do no harm.
    store
        .put_bytes("jobs/j/stages/a/b/c.txt", Bytes::from_static(b"c"))
        .await
        .unwrap();
    store.delete("jobs/j/stages/a/b/c.txt").await.unwrap();
    assert!(
        !root.join("jobs").exists(),
        "emptied directories are removed"
    );
    std::fs::create_dir_all(root.join("jobs/k/empty")).unwrap();
    assert!(store.list("jobs").await.unwrap().is_empty());
    assert_eq!(store.head("jobs/k/empty").await.unwrap(), None);
    assert_eq!(store.head("jobs/k").await.unwrap(), None);
    store
        .put_bytes("jobs/k/empty/file", Bytes::from_static(b"ok"))
        .await
        .unwrap();
    assert_eq!(
        keys(&store.list("jobs").await.unwrap()),
        ["jobs/k/empty/file"]
    );

    // delete_prefix also removes staging files that an interrupted upload left behind.
    std::fs::write(root.join("jobs/k/empty/file#1"), b"partial").unwrap();
    assert_eq!(
        store.list("jobs/k").await.unwrap().len(),
        1,
        "staging files are not listed"
    );
    assert_eq!(store.delete_prefix("jobs/k").await.unwrap(), 1);
    assert!(!root.join("jobs/k").exists());
}

#[tokio::test]
async fn from_url_variants() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("a/b/artifacts");
    let url = format!("file://{}", root.display());
    let store = ArtifactStore::from_url(&url).unwrap();
    assert!(root.is_dir(), "the directory is created");
    store
        .put_bytes("k", Bytes::from_static(b"v"))
        .await
        .unwrap();
    assert_eq!(std::fs::read(root.join("k")).unwrap(), b"v");
    let again = ArtifactStore::from_url(&format!("{url}/")).unwrap();
    assert_eq!(again.get_bytes("k").await.unwrap(), &b"v"[..]);

    let memory = ArtifactStore::from_url("memory://").unwrap();
    assert_eq!(memory.describe(), "memory://");

    let s3 = ArtifactStore::from_url("s3://bucket/some/prefix").unwrap();
    assert!(
        s3.describe().starts_with("s3://bucket/some/prefix"),
        "{}",
        s3.describe()
    );

    for bad in [
        "ftp://host/x",
        "not a url",
        "file://remotehost/x",
        "s3://",
        "s3://key:secret@bucket/p",
        "s3://bucket/a/../b",
        "s3://bucket/p?x=1",
        "memory://something",
    ] {
        let Err(err) = ArtifactStore::from_url(bad) else {
            panic!("{bad} was accepted");
        };
        assert!(
            matches!(
                err,
                ArtifactError::InvalidUrl(_)
                    | ArtifactError::MalformedUrl { .. }
                    | ArtifactError::InvalidKey(_)
            ),
            "{bad}: {err:?}"
        );
        assert!(!err.to_string().contains("secret"), "{err}");
    }
}

#[test]
fn validate_key_table() {
    let long_ok = "a/".repeat(511) + "bc"; // 1024 bytes
    let too_long = "a".repeat(1025);
    let cases: &[(&str, bool)] = &[
        ("jobs/0190a1b2/input/video.mp4", true),
        ("jobs/x/stages/ingest/images/000.png", true),
        ("masks.zip", true),
        ("a b/ü-ñ_(1).png", true),
        ("...", true),
        ("a/.hidden", true),
        (&long_ok, true),
        ("", false),
        ("/abs", false),
        ("a/", false),
        ("a//b", false),
        (".", false),
        ("..", false),
        ("a/./b", false),
        ("a/../b", false),
        ("../x", false),
        ("a\\b", false),
        ("a\nb", false),
        ("a\tb", false),
        ("a\u{0}b", false),
        ("a\u{85}b", false),
        ("file#1", false),
        (&too_long, false),
    ];
    for (key, ok) in cases {
        let result = validate_key(key);
        assert_eq!(result.is_ok(), *ok, "{key:?}: {result:?}");
        if let Err(err) = result {
            assert!(matches!(err, ArtifactError::InvalidKey(_)));
            let message = err.to_string();
            assert!(message.starts_with("invalid artifact key: "), "{message}");
            assert!(!message.ends_with('.'), "{message}");
        }
    }
    assert_eq!(long_ok.len(), 1024);
}

#[test]
fn store_is_send_sync_and_cheap_to_clone() {
    fn assert_send_sync<T: Send + Sync + Clone + 'static>() {}
    assert_send_sync::<ArtifactStore>();
    let store = ArtifactStore::in_memory();
    let clone = store.clone();
    assert_eq!(format!("{clone:?}"), "ArtifactStore(\"memory://\")");
}
