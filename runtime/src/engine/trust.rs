//! Whether a file may be loaded as code: like ssh with its keys, a shared library, and every directory
//! on its path, must be writable only by root or this user, or whoever else can write there chooses the
//! code this process runs. `LMSC_ALLOW_UNSAFE_ORT=1` overrides the check (a setup you vouch for).

use crate::error::{ort_failed, Result};
use std::os::unix::fs::MetadataExt;
use std::path::Path;

/// The variable that turns the permission check off.
pub const ALLOW_UNSAFE_ENV: &str = "LMSC_ALLOW_UNSAFE_ORT";

/// Refuses `lib` unless it, its symlink target and every directory above either are owned by root or
/// this user and not writable by group or others. A world-writable directory with the sticky bit (`/tmp`)
/// passes: others can add names there but not replace ours.
pub(crate) fn check_trusted(lib: &Path) -> Result<()> {
    if std::env::var_os(ALLOW_UNSAFE_ENV).is_some_and(|v| v == "1") {
        return Ok(());
    }
    let io = |e: std::io::Error| {
        ort_failed!(
            "cannot check the ONNX Runtime library {}: {e}",
            lib.display()
        )
    };
    let typed = std::path::absolute(lib).map_err(io)?;
    let real = std::fs::canonicalize(lib).map_err(io)?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    let dirs = real.ancestors().skip(1).chain(typed.ancestors().skip(1));
    std::iter::once((real.as_path(), false))
        .chain(dirs.map(|d| (d, true)))
        .try_for_each(|(p, is_dir)| check_one(lib, p, is_dir, me))
}

fn check_one(lib: &Path, p: &Path, is_dir: bool, me: u32) -> Result<()> {
    let m = std::fs::metadata(p).map_err(|e| {
        ort_failed!(
            "cannot check the ONNX Runtime library {}: {}: {e}",
            lib.display(),
            p.display()
        )
    })?;
    let what = if is_dir { "directory" } else { "file" };
    let why = if m.uid() != 0 && m.uid() != me {
        format!(
            "{what} {} belongs to uid {}, neither root nor you (uid {me})",
            p.display(),
            m.uid()
        )
    } else if m.mode() & 0o022 != 0 && !(is_dir && m.mode() & 0o1000 != 0) {
        let who = match m.mode() & 0o022 {
            0o020 => "group",
            0o002 => "others",
            _ => "group and others",
        };
        format!(
            "{what} {} is writable by {who} (mode {:o}), who could replace the code it runs",
            p.display(),
            m.mode() & 0o7777
        )
    } else {
        return Ok(());
    };
    Err(ort_failed!(
        "refusing to load ONNX Runtime from {}: {why}; fix the ownership or permissions (chmod go-w), or \
         set {ALLOW_UNSAFE_ENV}=1 to load it anyway",
        lib.display()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn chmod(p: &Path, mode: u32) {
        std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).unwrap();
    }

    #[test]
    fn private_file_passes_and_writable_file_or_directory_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("lib");
        std::fs::create_dir(&dir).unwrap();
        chmod(&dir, 0o755);
        let lib = dir.join("libonnxruntime.so");
        std::fs::write(&lib, b"not really").unwrap();
        chmod(&lib, 0o644);
        check_trusted(&lib).unwrap();

        chmod(&lib, 0o664);
        let err = check_trusted(&lib).unwrap_err().to_string();
        assert!(
            err.contains("writable by group") && err.contains(ALLOW_UNSAFE_ENV),
            "{err}"
        );
        chmod(&lib, 0o644);

        // A writable directory without the sticky bit lets others swap the file: refused.
        chmod(&dir, 0o777);
        let err = check_trusted(&lib).unwrap_err().to_string();
        assert!(
            err.contains("directory") && err.contains("group and others"),
            "{err}"
        );
        // With the sticky bit (as /tmp) they cannot replace our entry.
        chmod(&dir, 0o1777);
        check_trusted(&lib).unwrap();
        chmod(&dir, 0o755);

        // Through a symlink, the target's directories count as well.
        let link_dir = tmp.path().join("link");
        std::fs::create_dir(&link_dir).unwrap();
        let link = link_dir.join("libonnxruntime.so");
        std::os::unix::fs::symlink(&lib, &link).unwrap();
        check_trusted(&link).unwrap();
        chmod(&dir, 0o775);
        assert!(check_trusted(&link).is_err());
        chmod(&dir, 0o755);
    }
}
