//! Whether a file may be loaded as code: like ssh with its keys, a shared library, and every directory
//! on its path, must be writable only by root or this user, or whoever else can write there chooses the
//! code this process runs. `LMSC_ALLOW_UNSAFE_ORT=1` overrides the check (a setup you vouch for).

use crate::error::{ort_failed, Result};
use std::ffi::OsString;
use std::os::unix::fs::MetadataExt;
use std::path::{Component, Path, PathBuf};

/// The variable that turns the permission check off.
pub const ALLOW_UNSAFE_ENV: &str = "LMSC_ALLOW_UNSAFE_ORT";

/// Refuses `lib` unless it, its symlink target and every directory a lookup of it passes through (the
/// typed path's, each hop of a symlink chain's, the target's) are owned by root or this user and not
/// writable by group or others: whoever can write any of them can redirect the chain. A world-writable
/// directory with the sticky bit (`/tmp`) passes: others can add names there but not replace ours.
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
    let (real, dirs) = lookup(&typed).map_err(io)?;
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    std::iter::once((real.as_path(), false))
        .chain(dirs.iter().map(|d| (d.as_path(), true)))
        .try_for_each(|(p, is_dir)| check_one(lib, p, is_dir, me))
}

/// Most symlinks one lookup follows, as Linux's `ELOOP` limit.
const MAX_HOPS: usize = 40;

/// Resolves the absolute `path` component by component as the kernel does and returns its target
/// and every directory a name was looked up in, in order and without repeats: the typed path's, those
/// of each symlink on the way (intermediate hops included) and the target's.
fn lookup(path: &Path) -> std::io::Result<(PathBuf, Vec<PathBuf>)> {
    let mut pending: Vec<OsString> = Vec::new();
    let push = |pending: &mut Vec<OsString>, p: &Path| {
        let parts: Vec<OsString> = p
            .components()
            .filter_map(|c| match c {
                Component::Normal(n) => Some(n.to_os_string()),
                Component::ParentDir => Some("..".into()),
                _ => None,
            })
            .collect();
        pending.extend(parts.into_iter().rev());
    };
    push(&mut pending, path);
    let mut cur = PathBuf::from("/");
    let mut dirs: Vec<PathBuf> = Vec::new();
    let mut hops = 0;
    while let Some(name) = pending.pop() {
        if name == ".." {
            cur.pop();
            continue;
        }
        if !dirs.contains(&cur) {
            dirs.push(cur.clone());
        }
        let next = cur.join(&name);
        if !std::fs::symlink_metadata(&next)?.file_type().is_symlink() {
            cur = next;
            continue;
        }
        hops += 1;
        if hops > MAX_HOPS {
            return Err(std::io::Error::other(format!(
                "more than {MAX_HOPS} symlinks on the way to {}",
                next.display()
            )));
        }
        let target = std::fs::read_link(&next)?;
        if target.is_absolute() {
            cur = PathBuf::from("/");
        }
        push(&mut pending, &target);
    }
    Ok((cur, dirs))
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

    /// A chain `entry/lib.so -> hop/mid.so -> lib/libonnxruntime.so`: a writable `hop` lets others
    /// point `mid.so` anywhere, though it is neither the typed path's directory nor the target's.
    #[test]
    fn every_hop_of_a_symlink_chain_counts() {
        let tmp = tempfile::tempdir().unwrap();
        let mk = |name: &str| {
            let d = tmp.path().join(name);
            std::fs::create_dir(&d).unwrap();
            chmod(&d, 0o755);
            d
        };
        let (dir, hop, entry) = (mk("lib"), mk("hop"), mk("entry"));
        let lib = dir.join("libonnxruntime.so");
        std::fs::write(&lib, b"not really").unwrap();
        chmod(&lib, 0o644);
        std::os::unix::fs::symlink(&lib, hop.join("mid.so")).unwrap();
        // Relative, through `..`: resolved against the link's own directory.
        std::os::unix::fs::symlink("../hop/mid.so", entry.join("lib.so")).unwrap();
        let typed = entry.join("lib.so");
        check_trusted(&typed).unwrap();
        let (real, dirs) = lookup(&typed).unwrap();
        assert_eq!(real, std::fs::canonicalize(&lib).unwrap());
        let hop_real = std::fs::canonicalize(&hop).unwrap();
        assert!(dirs.contains(&hop_real), "{dirs:?}");

        chmod(&hop, 0o777);
        let err = check_trusted(&typed).unwrap_err().to_string();
        assert!(
            err.contains(&hop_real.display().to_string()) && err.contains("group and others"),
            "{err}"
        );
        chmod(&hop, 0o755);

        // A loop is an error, not a hang.
        std::os::unix::fs::symlink("b", hop.join("a")).unwrap();
        std::os::unix::fs::symlink("a", hop.join("b")).unwrap();
        assert!(check_trusted(&hop.join("a")).is_err());
    }
}
