//! Output files are written to a temporary file in the target folder and renamed when
//! complete, so that an interrupted or failed run never leaves a half-written file.

use std::path::{Path, PathBuf};

/// Write `path` by calling `write` on a temporary path beside it, then renaming. A failure
/// names the path and counts as the environment's (exit 2): a full disk, a permission, a
/// read-only file system ("No space left on device" used to come with no path, exit 1).
pub fn write_atomic<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), anyhow::Error>
where
    E: Into<anyhow::Error>,
{
    let tmp = temp_path(path);
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        let e: anyhow::Error = e.into();
        return Err(
            crate::error::UsageError(format!("{}: cannot write: {e}", path.display())).into(),
        );
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        crate::error::UsageError(format!("{}: cannot write: {e}", path.display())).into()
    })
}

/// `DIR/.NAME.<pid>.tmp.EXT` (the extension kept, so that encoders that look at it still work).
pub fn temp_path(path: &Path) -> PathBuf {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("out");
    let ext = path.extension().and_then(|s| s.to_str()).unwrap_or("tmp");
    dir.join(format!(".{stem}.{}.tmp.{ext}", std::process::id()))
}
