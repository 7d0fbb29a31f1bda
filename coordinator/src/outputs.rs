//! Output paths, checked before anything renders: a render that cannot write its image
//! must fail at once with the path to change, not after hours of work that would then be
//! lost.
//!
//! Every output is written atomically (`kugel_shared::image::write_atomically`): a
//! temporary file in the target's folder, renamed over the target. So a target must be
//! a path in a folder this process can write, and either absent or an ordinary file:
//! the rename would replace a device node, a FIFO or a socket with an image, and fails
//! on a folder.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, Result};
use kugel_shared::image::{in_the_way, output_folder, InTheWay};

/// Refuse `path` as an output (`what` names the option, e.g. `-o`) unless its folder
/// exists and can be written and the path is absent or an ordinary file.
pub fn check_output_path(path: &Path, what: &str) -> Result<()> {
    check_output_paths([path], what)
}

/// [`check_output_path`] for many paths (an animation's frames): each folder is probed
/// once.
pub fn check_output_paths<'a>(paths: impl IntoIterator<Item = &'a Path>, what: &str) -> Result<()> {
    let mut folders = BTreeSet::new();
    for path in paths {
        check_target(path, what)?;
        folders.insert(output_folder(path).to_owned());
    }
    for dir in folders {
        check_folder(&dir, what)?;
    }
    Ok(())
}

/// The target itself: absent, or an ordinary file (or a link to one).
fn check_target(path: &Path, what: &str) -> Result<()> {
    if path.as_os_str().is_empty() {
        bail!("{what}: the output path is empty; give a file name such as out.exr");
    }
    match in_the_way(path) {
        Some(InTheWay::Folder) => bail!(
            "{what} {} is a folder; give a file path inside it, such as {}",
            path.display(),
            path.join("out.exr").display()
        ),
        Some(InTheWay::Special) => bail!(
            "{what} {} exists and is not an ordinary file (a device, FIFO or socket), which writing the image would replace; choose another path",
            path.display()
        ),
        None => Ok(()),
    }
}

/// The folder exists and a file can be created, written, synced and removed in it.
fn check_folder(dir: &Path, what: &str) -> Result<()> {
    if !dir.is_dir() {
        bail!(
            "output folder {} of {what} does not exist: create it or choose another path",
            dir.display()
        );
    }
    let probe = tempfile::Builder::new()
        .prefix(".kugel-write-probe")
        .tempfile_in(dir)
        .and_then(|mut f| {
            f.write_all(b"probe")?;
            f.as_file().sync_all()?;
            Ok(f)
        });
    match probe {
        Ok(f) => {
            drop(f);
            Ok(())
        }
        Err(e) => bail!(
            "cannot write to the output folder {} of {what}: {e}; fix its permissions or choose another path",
            dir.display()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_bad_target_is_named_before_anything_renders() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        check_output_path(&d.join("new.exr"), "-o").unwrap();
        std::fs::write(d.join("old.exr"), b"x").unwrap();
        check_output_path(&d.join("old.exr"), "-o").unwrap();
        assert_eq!(
            std::fs::read(d.join("old.exr")).unwrap(),
            b"x",
            "a check writes nothing"
        );
        let e = check_output_path(d, "-o").unwrap_err().to_string();
        assert!(e.contains("is a folder"), "{e}");
        let e = check_output_path(&d.join("none/x.exr"), "--png")
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not exist") && e.contains("--png"), "{e}");
        let e = check_output_path(Path::new(""), "-o").unwrap_err().to_string();
        assert!(e.contains("empty"), "{e}");
        #[cfg(unix)]
        {
            let e = check_output_path(Path::new("/dev/null"), "-o").unwrap_err().to_string();
            assert!(e.contains("not an ordinary file"), "{e}");
        }
        // No probe file is left behind.
        let left: Vec<_> = std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, vec![std::ffi::OsString::from("old.exr")]);
    }
}
