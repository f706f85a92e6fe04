//! Output files written safely: never over an existing file unless asked, and through a
//! temporary name in the same folder renamed into place at the end (a reader never sees a
//! half-written file, a failed write leaves nothing behind).

use std::{
    fs::File,
    io::{BufWriter, Write},
    path::{Path, PathBuf},
};

/// An output file that could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OutputError {
    /// The file exists and overwriting was not asked for.
    #[error("{} already exists (give --overwrite to replace it)", .0.display())]
    Exists(PathBuf),
    /// An I/O error on the file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// A temporary name beside `target` in the same folder (so a rename into place is
/// atomic): `.NAME.PID.SUFFIX`.
pub fn temp_beside(target: &Path, suffix: &str) -> PathBuf {
    let name = target
        .file_name()
        .map_or_else(|| "output".into(), |n| n.to_string_lossy().into_owned());
    target.with_file_name(format!(".{name}.{}.{suffix}", std::process::id()))
}

/// A file being written under a temporary name; [`AtomicFile::commit`] renames it into place,
/// dropping it uncommitted removes it.
#[derive(Debug)]
pub struct AtomicFile {
    target: PathBuf,
    temp: PathBuf,
    writer: Option<BufWriter<File>>,
}

impl AtomicFile {
    /// Starts writing `target` (refused if it exists and `overwrite` is false).
    pub fn create(target: &Path, overwrite: bool) -> Result<AtomicFile, OutputError> {
        if !overwrite && target.exists() {
            return Err(OutputError::Exists(target.to_path_buf()));
        }
        let temp = temp_beside(target, "tmp");
        let file = File::create(&temp).map_err(|source| OutputError::Io {
            path: temp.clone(),
            source,
        })?;
        Ok(AtomicFile {
            target: target.to_path_buf(),
            temp,
            writer: Some(BufWriter::new(file)),
        })
    }

    /// The final path.
    pub fn path(&self) -> &Path {
        &self.target
    }

    /// Flushes, syncs and renames the file into place.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let io = |source| OutputError::Io {
            path: self.target.clone(),
            source,
        };
        if let Some(w) = self.writer.take() {
            let f = w.into_inner().map_err(|e| io(e.into_error()))?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&self.temp, &self.target).map_err(io)?;
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self.writer.as_mut() {
            Some(w) => w.write(buf),
            None => Err(std::io::Error::other("file already committed")),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self.writer.as_mut() {
            Some(w) => w.flush(),
            None => Ok(()),
        }
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.writer.take().is_some() {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

/// Writes `text` to `target` atomically.
pub fn write_text(target: &Path, text: &str, overwrite: bool) -> Result<(), OutputError> {
    let mut f = AtomicFile::create(target, overwrite)?;
    f.write_all(text.as_bytes())
        .map_err(|source| OutputError::Io {
            path: target.to_path_buf(),
            source,
        })?;
    f.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn existing_files_are_kept_and_failed_writes_leave_nothing() {
        let dir = std::env::temp_dir().join(format!("pumpbench-output-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.txt");
        write_text(&p, "one", false).unwrap();
        assert!(matches!(
            write_text(&p, "two", false),
            Err(OutputError::Exists(_))
        ));
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "one");
        write_text(&p, "two", true).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "two");
        {
            let mut f = AtomicFile::create(&dir.join("b.txt"), false).unwrap();
            f.write_all(b"partial").unwrap();
        }
        assert!(!dir.join("b.txt").exists());
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(left.len(), 1, "no temporary file left: {left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
