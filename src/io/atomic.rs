//! Atomic writes: every file this crate writes goes to a temporary name in the same folder,
//! is synced, then renamed over the target, so that a crash or a full disk never leaves a
//! half-written output or checkpoint (a reader sees the old file or the new one).

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// `dir/.name.tmp`: where atomic writers put data before the rename.
pub(crate) fn tmp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Writes `bytes` to `path` atomically (temporary file in the same folder, then rename).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_path(path);
    let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| Error::io(path, e))?;
    super::crash::crash_point("atomic.synced");
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Encodes `img` as PNG and writes it atomically.
pub(crate) fn save_image(img: &image::DynamicImage, path: &Path) -> Result<()> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::bad_file(path, format!("cannot encode PNG: {e}")))?;
    write_atomic(path, &buf.into_inner())
}
