//! Atomic writes: a file or a directory appears complete at its final path or not at all.
//!
//! Every SPACER crate that writes a file a user or a resumed run reads (contexts, scenes,
//! checkpoints, costmaps, figures, reports) writes it through this crate: the bytes go to a
//! temporary file in the destination's folder, which is then renamed over the destination.
//! A crash or a full disk therefore leaves the old file or no file, never a half-written one.
//!
//! # Examples
//!
//! ```
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("costs.json");
//! spacer_io::write_atomic(&path, b"[0.1, 0.9]")?;
//! assert_eq!(std::fs::read(&path)?, b"[0.1, 0.9]");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

use std::io::Write;
use std::path::{Path, PathBuf};

/// A failed atomic write: what was being done, to which path, and why.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file-system step failed.
    #[error("cannot {action} {}: {source}", path.display())]
    Io {
        /// The step ("create a temporary file for", "write", "rename onto", ...).
        action: &'static str,
        /// The destination (or the temporary directory being assembled).
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image could not be encoded.
    #[error("cannot encode the image for {}: {source}", path.display())]
    Encode {
        /// The destination.
        path: PathBuf,
        /// The underlying error.
        source: image::ImageError,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

fn io_error<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        action,
        path: path.to_path_buf(),
        source,
    }
}

/// The folder a file at `path` lives in (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// A temporary file beside `path` that will be renamed onto it, with the permissions the
/// destination will keep: an existing file's own, or else those of a file created the usual
/// way (read and write for all, less the process's umask). The temporary file crate's default
/// (owner only) would otherwise become the destination's.
fn temporary_beside(path: &Path) -> Result<tempfile::NamedTempFile> {
    let existing = std::fs::metadata(path)
        .ok()
        .filter(|m| m.is_file())
        .map(|m| m.permissions());
    let mut builder = tempfile::Builder::new();
    builder.prefix(".spacer-").suffix(".tmp");
    if existing.is_none() {
        if let Some(p) = creation_permissions() {
            builder.permissions(p);
        }
    }
    let tmp = builder
        .tempfile_in(parent_dir(path))
        .map_err(io_error("create a temporary file for", path))?;
    if let Some(p) = existing {
        std::fs::set_permissions(tmp.path(), p)
            .map_err(io_error("copy the permissions of", path))?;
    }
    Ok(tmp)
}

/// The mode `File::create` asks for, 0o666, which the operating system masks by the umask
/// when the file is created.
#[cfg(unix)]
fn creation_permissions() -> Option<std::fs::Permissions> {
    use std::os::unix::fs::PermissionsExt;
    Some(std::fs::Permissions::from_mode(0o666))
}

#[cfg(not(unix))]
fn creation_permissions() -> Option<std::fs::Permissions> {
    None
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Writes `path` atomically with `write`, which receives the temporary file.
///
/// Use this for writers that stream (safetensors, encoders); a failure in `write` removes the
/// temporary file and leaves `path` as it was.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> Result<()> {
    let mut tmp = temporary_beside(path)?;
    write(tmp.as_file_mut()).map_err(io_error("write", path))?;
    tmp.as_file_mut().flush().map_err(io_error("write", path))?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .map_err(io_error("rename onto", path))?;
    Ok(())
}

/// Writes several files together: each `(path, bytes)` first goes to a temporary file beside
/// its path, and only when every one of them is written are they all renamed into place. A
/// failed write leaves every destination as it was and no temporary file behind.
pub fn write_all_atomic(files: &[(PathBuf, Vec<u8>)]) -> Result<()> {
    let mut staged = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        let mut tmp = temporary_beside(path)?;
        tmp.as_file_mut()
            .write_all(bytes)
            .and_then(|()| tmp.as_file().sync_all())
            .map_err(io_error("write", path))?;
        staged.push((tmp, path));
    }
    for (tmp, path) in staged {
        tmp.persist(path)
            .map_err(|e| e.error)
            .map_err(io_error("rename onto", path))?;
    }
    Ok(())
}

/// Saves an image buffer (RGB, grey, ...) as PNG at `path` atomically.
pub fn save_png_atomic<P>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>, path: &Path) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let mut encoded = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut encoded),
        image::ImageFormat::Png,
    )
    .map_err(|source| Error::Encode {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, &encoded)
}

/// `dir` with `suffix` appended to its last component (`run/best` -> `run/best.tmp`).
pub fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    dir.with_file_name(format!("{name}{suffix}"))
}

/// Builds the directory `dir` atomically: `fill` writes every file into a fresh sibling
/// `<dir>.tmp`, which then takes `dir`'s place (an existing `dir` is moved to `<dir>.old`
/// first and removed after).
///
/// A failure in `fill` leaves `dir` untouched. A crash between the two renames leaves the
/// complete new directory at `<dir>.tmp` and the old one at `<dir>.old`.
pub fn write_dir_atomic<E: From<Error>>(
    dir: &Path,
    fill: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let tmp = sibling(dir, ".tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_error("remove the stale", &tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io_error("create", &tmp))?;
    fill(&tmp)?;
    if dir.exists() {
        let old = sibling(dir, ".old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io_error("remove the stale", &old))?;
        }
        std::fs::rename(dir, &old).map_err(io_error("move aside", dir))?;
        std::fs::rename(&tmp, dir).map_err(io_error("rename onto", dir))?;
        std::fs::remove_dir_all(&old).map_err(io_error("remove", &old))?;
    } else {
        std::fs::rename(&tmp, dir).map_err(io_error("rename onto", dir))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn a_new_file_gets_the_umask_mode_and_a_replaced_file_keeps_its_own() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let mode = |p: &Path| std::fs::metadata(p).expect("metadata").permissions().mode() & 0o777;
        let plain = dir.path().join("plain");
        std::fs::File::create(&plain).expect("create");
        let (new, several) = (dir.path().join("new.png"), dir.path().join("several"));
        write_atomic(&new, b"1").expect("write");
        write_all_atomic(&[(several.clone(), b"1".to_vec())]).expect("write all");
        assert_eq!(mode(&new), mode(&plain));
        assert_eq!(mode(&several), mode(&plain));
        std::fs::set_permissions(&new, std::fs::Permissions::from_mode(0o640)).expect("chmod");
        write_atomic(&new, b"2").expect("rewrite");
        assert_eq!(mode(&new), 0o640);
        assert_eq!(std::fs::read(&new).expect("read"), b"2");
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.json");
        write_atomic(&path, b"old").expect("first write");
        let failed = write_atomic_with(&path, |f| {
            f.write_all(b"half")?;
            Err(std::io::Error::other("disk full"))
        });
        assert!(matches!(
            failed,
            Err(Error::Io {
                action: "write",
                ..
            })
        ));
        assert_eq!(std::fs::read(&path).expect("read"), b"old");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.json")]);
    }

    #[test]
    fn a_directory_is_replaced_whole_or_not_at_all() {
        let root = tempfile::tempdir().expect("tempdir");
        let dir = root.path().join("best");
        write_dir_atomic::<Error>(&dir, |d| write_atomic(&d.join("w"), b"1")).expect("first");
        write_dir_atomic::<Error>(&dir, |d| write_atomic(&d.join("w"), b"2")).expect("second");
        assert_eq!(std::fs::read(dir.join("w")).expect("read"), b"2");
        let failed = write_dir_atomic::<Error>(&dir, |d| {
            write_atomic(&d.join("w"), b"3")?;
            Err(Error::Io {
                action: "write",
                path: d.to_path_buf(),
                source: std::io::Error::other("interrupted"),
            })
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read(dir.join("w")).expect("read"), b"2");
        assert!(!sibling(&dir, ".old").exists());
    }

    #[test]
    fn several_files_are_written_together_or_not_at_all() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        write_all_atomic(&[(a.clone(), b"1".to_vec()), (b.clone(), b"2".to_vec())]).expect("both");
        assert_eq!(std::fs::read(&b).expect("b"), b"2");
        let missing = dir.path().join("no/such/folder/c");
        let failed = write_all_atomic(&[(a.clone(), b"3".to_vec()), (missing, b"4".to_vec())]);
        assert!(failed.is_err());
        assert_eq!(
            std::fs::read(&a).expect("a"),
            b"1",
            "the first file was not replaced"
        );
        assert_eq!(std::fs::read_dir(dir.path()).expect("list").count(), 2);
    }

    #[test]
    fn a_png_reads_back_pixel_for_pixel() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("c.png");
        let img = image::RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 7]));
        save_png_atomic(&img, &path).expect("save");
        let back = image::open(&path).expect("open").to_rgb8();
        assert_eq!(back, img);
    }
}
