//! Transfers with bounded memory: files and directories uploaded in one put or a multipart
//! upload, objects read as streams and downloaded through temporary files.

use std::io::{self, Read, Seek, SeekFrom};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use bytes::{Bytes, BytesMut};
use futures::stream::{self, BoxStream, StreamExt, TryStreamExt};
use object_store::{
    GetOptions, GetRange, GetResultPayload, ObjectStore, ObjectStoreExt, WriteMultipart,
};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWriteExt};

use crate::error::{store_error, with_path};
use crate::key::{join_key, location, normalize_prefix, validate_key};
use crate::{ArtifactError, ArtifactStore, ObjectInfo};

/// Objects larger than this are uploaded with a multipart upload; smaller ones with one put.
pub const MULTIPART_THRESHOLD: u64 = 16 * 1024 * 1024;

/// Size of each part of a multipart upload (S3 needs at least 5 MiB for all but the last).
pub const PART_SIZE: usize = 8 * 1024 * 1024;

/// Parts of one multipart upload in flight at once. Together with [`PART_SIZE`] this bounds the
/// memory of one upload to about `(PART_CONCURRENCY + 1) * PART_SIZE`.
const PART_CONCURRENCY: usize = 4;

/// Files transferred at once by [`ArtifactStore::put_dir`] and
/// [`ArtifactStore::download_prefix`].
const FILE_CONCURRENCY: usize = 4;

/// Chunk size of streams read from the local filesystem backend.
const LOCAL_READ_CHUNK: usize = 256 * 1024;

/// How [`ArtifactStore::put_file`] sent a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum UploadKind {
    Single,
    Multipart,
}

impl ArtifactStore {
    /// Uploads the file at `path` to `key` and returns its size.
    ///
    /// The file is streamed: one put up to [`MULTIPART_THRESHOLD`], a multipart upload above,
    /// which is aborted on failure so that no partial object remains.
    pub async fn put_file(&self, key: &str, path: &Path) -> Result<u64, ArtifactError> {
        self.put_file_inner(key, path).await.map(|(size, _)| size)
    }

    async fn put_file_inner(
        &self,
        key: &str,
        path: &Path,
    ) -> Result<(u64, UploadKind), ArtifactError> {
        let location = location(key)?;
        let mut file = tokio::fs::File::open(path)
            .await
            .map_err(|e| with_path(e, path))?;
        let head = read_up_to(&mut file, MULTIPART_THRESHOLD as usize + 1).await?;
        if head.len() as u64 <= MULTIPART_THRESHOLD {
            let size = head.len() as u64;
            self.put_bytes(key, head).await?;
            return Ok((size, UploadKind::Single));
        }

        let upload = self
            .inner
            .store
            .put_multipart(&location)
            .await
            .map_err(|e| store_error(key, e))?;
        let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_SIZE);
        let streamed: Result<u64, ArtifactError> = async {
            let mut size = head.len() as u64;
            writer.put(head);
            loop {
                writer
                    .wait_for_capacity(PART_CONCURRENCY)
                    .await
                    .map_err(|e| store_error(key, e))?;
                let chunk = read_up_to(&mut file, PART_SIZE).await?;
                if chunk.is_empty() {
                    return Ok(size);
                }
                size += chunk.len() as u64;
                writer.put(chunk);
            }
        }
        .await;
        match streamed {
            Ok(size) => {
                // `finish` aborts the upload itself when completing fails.
                writer.finish().await.map_err(|e| store_error(key, e))?;
                tracing::debug!(key, size, "artifact stored with a multipart upload");
                Ok((size, UploadKind::Multipart))
            }
            Err(e) => {
                if let Err(abort) = writer.abort().await {
                    tracing::warn!(key, error = %abort, "could not abort multipart upload");
                }
                Err(e)
            }
        }
    }

    /// Uploads every file under `dir`, recursively, to `prefix/<relative path>` and returns what
    /// was written, sorted by key.
    ///
    /// Symbolic links to files are followed; symbolic links to directories are skipped.
    pub async fn put_dir(
        &self,
        prefix: &str,
        dir: &Path,
    ) -> Result<Vec<ObjectInfo>, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        let root = dir.to_owned();
        let files = tokio::task::spawn_blocking(move || walk_files(&root))
            .await
            .map_err(io::Error::other)??;
        let uploads = files
            .into_iter()
            .map(|(relative, path)| {
                let key = join_key(&prefix, &relative);
                validate_key(&key)?;
                Ok((key, path))
            })
            .collect::<Result<Vec<_>, ArtifactError>>()?;
        let mut written: Vec<ObjectInfo> = stream::iter(uploads)
            .map(|(key, path)| async move {
                let size = self.put_file(&key, &path).await?;
                Ok::<_, ArtifactError>(ObjectInfo {
                    key,
                    size,
                    last_modified: now_ms(),
                })
            })
            .buffer_unordered(FILE_CONCURRENCY)
            .try_collect()
            .await?;
        written.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(written)
    }

    /// Streams the object at `key`, or the part of it in `range`.
    ///
    /// The returned [`ObjectInfo`] describes the whole object (its `size` is the object's size,
    /// not the range's). The end of `range` is clamped to the object's size; a range that is
    /// empty or starts at or past the end yields an empty stream.
    pub async fn get_stream(
        &self,
        key: &str,
        range: Option<Range<u64>>,
    ) -> Result<(ObjectInfo, BoxStream<'static, Result<Bytes, ArtifactError>>), ArtifactError> {
        let location = location(key)?;
        if let Some(r) = &range
            && r.start >= r.end
        {
            let info = self
                .head(key)
                .await?
                .ok_or_else(|| ArtifactError::NotFound(key.to_owned()))?;
            return Ok((info, stream::empty().boxed()));
        }
        let options = GetOptions::new().with_range(range.clone().map(GetRange::from));
        let result = match self.inner.store.get_opts(&location, options).await {
            Ok(result) => result,
            Err(object_store::Error::NotFound { .. }) => {
                return Err(ArtifactError::NotFound(key.to_owned()));
            }
            Err(e) => {
                // A range starting past the end is refused by the backends: answer it with an
                // empty stream, like an empty range.
                if let Some(r) = &range
                    && let Some(info) = self.head(key).await?
                    && r.start >= info.size
                {
                    return Ok((info, stream::empty().boxed()));
                }
                return Err(store_error(key, e));
            }
        };
        let info = ObjectInfo::from_meta(key.to_owned(), &result.meta);
        let key = key.to_owned();
        let body = match result.payload {
            GetResultPayload::File(file, path) => local_file_stream(file, path, result.range),
            GetResultPayload::Stream(s) => s.map_err(move |e| store_error(&key, e)).boxed(),
        };
        Ok((info, body))
    }

    /// Downloads the object at `key` to `path` and returns its size.
    ///
    /// The data goes to a temporary file next to `path` that is renamed over `path` once
    /// complete, so `path` never holds a partial download. Missing parent directories are
    /// created.
    pub async fn download_to(&self, key: &str, path: &Path) -> Result<u64, ArtifactError> {
        let (info, mut body) = self.get_stream(key, None).await?;
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
            _ => PathBuf::from("."),
        };
        tokio::fs::create_dir_all(&parent)
            .await
            .map_err(|e| with_path(e, &parent))?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let temp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".part")
            .tempfile_in(&parent)
            .map_err(|e| with_path(e, &parent))?;
        let mut file = tokio::fs::File::from_std(temp.as_file().try_clone()?);
        let mut size = 0u64;
        while let Some(chunk) = body.try_next().await? {
            file.write_all(&chunk).await?;
            size += chunk.len() as u64;
        }
        file.flush().await?;
        drop(file);
        if size != info.size {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!("{key}: got {size} of {} bytes", info.size),
            )
            .into());
        }
        let dest = path.to_owned();
        tokio::task::spawn_blocking(move || {
            temp.persist(&dest).map_err(|e| with_path(e.error, &dest))
        })
        .await
        .map_err(io::Error::other)??;
        Ok(size)
    }

    /// Downloads every object under `prefix` to `dir/<path relative to prefix>` and returns how
    /// many were written.
    pub async fn download_prefix(&self, prefix: &str, dir: &Path) -> Result<usize, ArtifactError> {
        let prefix = normalize_prefix(prefix)?;
        let objects = self.list(&prefix).await?;
        let downloads: Vec<(String, PathBuf)> = objects
            .into_iter()
            .filter_map(|object| {
                let relative = if prefix.is_empty() {
                    object.key.as_str()
                } else {
                    object.key.strip_prefix(&prefix)?.strip_prefix('/')?
                };
                let dest = relative
                    .split('/')
                    .fold(dir.to_owned(), |path, part| path.join(part));
                Some((object.key, dest))
            })
            .collect();
        let count = downloads.len();
        stream::iter(downloads)
            .map(|(key, dest)| async move { self.download_to(&key, &dest).await })
            .buffer_unordered(FILE_CONCURRENCY)
            .try_for_each(|_| async { Ok(()) })
            .await?;
        Ok(count)
    }
}

/// Reads until `limit` bytes or the end of the input, whichever comes first.
async fn read_up_to<R: AsyncRead + Unpin>(reader: &mut R, limit: usize) -> io::Result<Bytes> {
    let mut buf = BytesMut::with_capacity(limit);
    let mut limited = reader.take(limit as u64);
    while buf.len() < limit {
        if limited.read_buf(&mut buf).await? == 0 {
            break;
        }
    }
    Ok(buf.freeze())
}

/// Every file under `root` as (relative path with `/` separators, absolute path), sorted.
fn walk_files(root: &Path) -> Result<Vec<(String, PathBuf)>, ArtifactError> {
    let mut files = Vec::new();
    let mut pending = vec![(root.to_owned(), String::new())];
    while let Some((dir, relative)) = pending.pop() {
        for entry in std::fs::read_dir(&dir).map_err(|e| with_path(e, &dir))? {
            let entry = entry?;
            let name = entry.file_name();
            let name = name.to_str().ok_or_else(|| {
                ArtifactError::InvalidKey(format!(
                    "{}: file name is not valid utf-8",
                    entry.path().display()
                ))
            })?;
            let child = join_key(&relative, name);
            let file_type = entry.file_type()?;
            if file_type.is_dir() {
                pending.push((entry.path(), child));
            } else if file_type.is_file()
                || (file_type.is_symlink() && std::fs::metadata(entry.path())?.is_file())
            {
                files.push((child, entry.path()));
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Streams `range` of a local file in [`LOCAL_READ_CHUNK`] chunks, off the async runtime.
fn local_file_stream(
    file: std::fs::File,
    path: PathBuf,
    range: Range<u64>,
) -> BoxStream<'static, Result<Bytes, ArtifactError>> {
    let state = (file, path, range.start, range.end - range.start, true);
    stream::try_unfold(
        state,
        |(mut file, path, start, remaining, first)| async move {
            if remaining == 0 {
                return Ok(None);
            }
            let (file, path, chunk) = tokio::task::spawn_blocking(move || {
                if first {
                    file.seek(SeekFrom::Start(start))?;
                }
                let want = remaining.min(LOCAL_READ_CHUNK as u64);
                let mut chunk = Vec::with_capacity(want as usize);
                (&mut file).take(want).read_to_end(&mut chunk)?;
                if chunk.is_empty() {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        format!("{} ended early", path.display()),
                    ));
                }
                Ok((file, path, chunk))
            })
            .await
            .map_err(io::Error::other)??;
            let read = chunk.len() as u64;
            Ok(Some((
                Bytes::from(chunk),
                (file, path, start, remaining - read, false),
            )))
        },
    )
    .boxed()
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(len: usize, seed: u64) -> Vec<u8> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 33) as u8
            })
            .collect()
    }

    #[tokio::test]
    async fn put_file_picks_single_put_or_multipart_by_size() {
        let dir = tempfile::tempdir().unwrap();
        let stores = [
            ArtifactStore::in_memory(),
            ArtifactStore::local(&dir.path().join("store")).unwrap(),
        ];
        let exact = dir.path().join("exact.bin");
        let exact_data = pattern(MULTIPART_THRESHOLD as usize, 1);
        std::fs::write(&exact, &exact_data).unwrap();
        let large = dir.path().join("large.bin");
        let large_data = pattern(MULTIPART_THRESHOLD as usize + 3 * PART_SIZE / 2 + 7, 2);
        std::fs::write(&large, &large_data).unwrap();
        for store in stores {
            let (size, kind) = store.put_file_inner("a/exact.bin", &exact).await.unwrap();
            assert_eq!((size, kind), (MULTIPART_THRESHOLD, UploadKind::Single));
            assert_eq!(store.get_bytes("a/exact.bin").await.unwrap(), exact_data);

            let (size, kind) = store.put_file_inner("a/large.bin", &large).await.unwrap();
            assert_eq!(size, large_data.len() as u64);
            assert_eq!(kind, UploadKind::Multipart);
            assert!(store.get_bytes("a/large.bin").await.unwrap() == large_data);
        }
    }
}
