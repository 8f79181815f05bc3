//! File helpers shared by the subcommands.

use std::path::Path;

use openglue::Error;

pub fn read(path: &Path) -> Result<Vec<u8>, Error> {
    std::fs::read(path)
        .map_err(|e| Error::Io { path: path.display().to_string(), message: format!("cannot read: {e}") })
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let io = |e: std::io::Error| Error::Io { path: path.display().to_string(), message: format!("cannot write: {e}") };
    let name = path
        .file_name()
        .ok_or_else(|| Error::Io { path: path.display().to_string(), message: "not a file path".into() })?;
    let tmp = path.with_file_name(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Refuses outputs that would overwrite an input.
pub fn check_outputs(inputs: &[&Path], outputs: &[&Path]) -> Result<(), Error> {
    let canon = |p: &Path| std::fs::canonicalize(p).ok();
    for o in outputs {
        let Some(co) = canon(o) else { continue };
        for i in inputs {
            if canon(i).as_ref() == Some(&co) {
                return Err(Error::Io {
                    path: o.display().to_string(),
                    message: "output path is also an input; refusing to overwrite it".into(),
                });
            }
        }
    }
    Ok(())
}
