//! The file IO that must be right once for the whole workspace: atomic writes (temp file, fsync,
//! rename, fsync of the directory) and reading a scenario config with the case library it names.
//!
//! **Invariant**: every checkpoint, snapshot, stage file and report is written by
//! [`write_atomic`]: a reader (or a restart after a crash) sees the old file or the new one, never
//! half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("cannot read config {path}: {source}")]
    ReadConfig { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Config {
        path: PathBuf,
        source: Box<sim::ConfigError>,
    },
}

/// Write `bytes` to `path` atomically and durably: a temporary file beside it, fsync, rename over
/// `path`, fsync of the directory. Creates the parent directory if needed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    let err = |source| FileError::Write {
        path: path.to_path_buf(),
        source,
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = written.and_then(|()| std::fs::rename(&tmp, path)) {
        // A full disk or a failed rename: no half-written temporary stays behind to fill it
        // further or to be mistaken for the file; the old `path`, if any, is untouched.
        let _ = std::fs::remove_file(&tmp);
        return Err(err(e));
    }
    if let Some(dir) = dir {
        // Best effort: some filesystems refuse to open a directory for syncing.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Read, parse and validate a scenario config file; a case library file it names is read too,
/// relative to the config's own folder.
pub fn load_scenario(path: &Path) -> Result<sim::Config, FileError> {
    let text = std::fs::read_to_string(path).map_err(|source| FileError::ReadConfig {
        path: path.to_path_buf(),
        source,
    })?;
    let folder = path.parent().unwrap_or(Path::new(""));
    sim::Config::from_toml_with_library(&text, |name| {
        let p = folder.join(name);
        std::fs::read_to_string(&p).map_err(|e| format!("cannot read {}: {e}", p.display()))
    })
    .map_err(|source| FileError::Config {
        path: path.to_path_buf(),
        source: Box::new(source),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ubrl-files-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn writes_whole_files_and_leaves_no_temporary() {
        let d = tmp("atomic");
        let p = d.join("sub/x.bin");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second, longer").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second, longer");
        let names: Vec<_> = std::fs::read_dir(d.join("sub"))
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("x.bin")]);
        // A path whose parent is a file cannot be written, and says which path.
        let e = write_atomic(&p.join("y"), b"z").unwrap_err().to_string();
        assert!(e.contains("x.bin/y"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_case_library_file_is_read_relative_to_the_config_and_checked() {
        let d = tmp("lib");
        std::fs::create_dir_all(&d).unwrap();
        let lib = "[[case]]\n[[case.vehicle]]\nside = \"left\"\noffset = 20.0\n\n[[case]]\n[[case.vehicle]]\nside = \"right\"\noffset = 5.0\nspeed = 3.0\n";
        std::fs::write(d.join("two.toml"), lib).unwrap();
        std::fs::write(
            d.join("c.toml"),
            "[scenario]\nkind = \"cases\"\nlibrary = \"two.toml\"\n",
        )
        .unwrap();
        let c = load_scenario(&d.join("c.toml")).unwrap();
        assert_eq!(c.scenario.library().unwrap().cases.len(), 2);
        std::fs::write(d.join("two.toml"), lib.replace("offset = 5.0", "offset = 500.0")).unwrap();
        let e = load_scenario(&d.join("c.toml")).unwrap_err().to_string();
        assert!(
            e.contains("c.toml") && e.contains("case 1: vehicle 0 is off the road"),
            "{e}"
        );
        std::fs::write(d.join("two.toml"), "").unwrap();
        let e = load_scenario(&d.join("c.toml")).unwrap_err().to_string();
        assert!(e.contains("two.toml") && e.contains("empty"), "{e}");
        let e = load_scenario(&d.join("missing.toml")).unwrap_err().to_string();
        assert!(e.contains("cannot read config") && e.contains("missing.toml"), "{e}");
        std::fs::remove_file(d.join("two.toml")).unwrap();
        let e = load_scenario(&d.join("c.toml")).unwrap_err().to_string();
        assert!(e.contains("cannot read") && e.contains("two.toml"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
