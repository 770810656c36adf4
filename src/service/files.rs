//! The job directory layout and atomic file writes.
//!
//! ```text
//! data-dir/jobs.db                 the job store
//! data-dir/jobs/{id}/input/...     the uploaded inputs, written before the 202
//! data-dir/jobs/{id}/result/...    mesh.{vtu,vtk,msh,inp} and report.json
//! data-dir/jobs/{id}/runs/{n}-{replica}/...  the same, per run, with a
//!                                  shared store (the row names the run)
//! data-dir/incoming/*.part         uploads being received (renamed into a
//!                                  job's input once it is accepted)
//! ```
//! Every file is written to a temporary name in the same directory, flushed
//! to disk and renamed, so a reader (or a restart after kill -9) sees either
//! the whole file or none.

use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;
use uuid::Uuid;

#[derive(Clone, Debug)]
pub struct DataDir {
    root: PathBuf,
}

impl DataDir {
    pub fn create(root: &Path) -> io::Result<DataDir> {
        fs::create_dir_all(root.join("jobs"))?;
        fs::create_dir_all(root.join("incoming"))?;
        Ok(DataDir {
            root: root.to_path_buf(),
        })
    }

    /// Where uploads are spooled as they arrive: on the data directory's
    /// filesystem, so that accepting one is a rename, not a copy.
    pub fn incoming(&self) -> PathBuf {
        self.root.join("incoming")
    }

    /// Removes the uploads a stopped process was still receiving (none of
    /// them was acknowledged); returns how many. With `older_than`, only
    /// those last written that long ago (other processes sharing the
    /// directory may be receiving the others).
    pub fn clear_incoming(&self, older_than: Option<Duration>) -> io::Result<usize> {
        let mut removed = 0;
        for entry in fs::read_dir(self.incoming())? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "part")
                && is_older(&path, older_than)
                && fs::remove_file(&path).is_ok()
            {
                removed += 1;
            }
        }
        Ok(removed)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn database(&self) -> PathBuf {
        self.root.join("jobs.db")
    }

    pub fn jobs(&self) -> PathBuf {
        self.root.join("jobs")
    }

    pub fn job(&self, id: Uuid) -> PathBuf {
        self.jobs().join(id.to_string())
    }

    pub fn input(&self, id: Uuid) -> PathBuf {
        self.job(id).join("input")
    }

    pub fn result(&self, id: Uuid) -> PathBuf {
        self.job(id).join("result")
    }

    /// Where one run of a job writes its results with a shared store: a
    /// directory of its own (the `attempts`-th start, by `replica`), so that
    /// a run that outlived its lease never writes into the results of the
    /// run that took the job over.
    pub fn run_result(&self, id: Uuid, attempts: u32, replica: &str) -> PathBuf {
        self.job(id)
            .join("runs")
            .join(format!("{attempts}-{replica}"))
    }

    /// The results of a job that ended: its recording run's directory with
    /// a shared store, else `result/`.
    pub fn result_of(&self, record: &super::store::JobRecord) -> PathBuf {
        match &record.finished_by {
            Some(replica) => self.run_result(record.id, record.attempts, replica),
            None => self.result(record.id),
        }
    }

    /// Removes a job's files; a missing directory is not an error.
    pub fn remove_job(&self, id: Uuid) -> io::Result<()> {
        match fs::remove_dir_all(self.job(id)) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }

    /// The job directories on disk (names that are UUIDs); with
    /// `older_than`, only those not modified for that long.
    pub fn job_ids_on_disk(&self, older_than: Option<Duration>) -> io::Result<Vec<Uuid>> {
        let mut ids = Vec::new();
        for entry in fs::read_dir(self.jobs())? {
            let entry = entry?;
            if let Some(id) = entry
                .file_name()
                .to_str()
                .and_then(|n| Uuid::parse_str(n).ok())
                .filter(|_| is_older(&entry.path(), older_than))
            {
                ids.push(id);
            }
        }
        Ok(ids)
    }
}

/// Whether `path` was last modified at least `age` ago (`None`: any age).
fn is_older(path: &Path, age: Option<Duration>) -> bool {
    let Some(age) = age else { return true };
    fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|elapsed| elapsed >= age)
}

/// Writes `path` atomically: temp file in the same directory, fsync, rename, fsync of the directory.
pub fn write_atomically(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    let dir = path.parent().ok_or_else(|| {
        io::Error::new(io::ErrorKind::InvalidInput, "a file path needs a directory")
    })?;
    fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "a file path needs a name"))?;
    let temp = dir.join(format!(".{name}.{}.tmp", Uuid::new_v4().simple()));
    let result = (|| {
        let mut out = BufWriter::new(File::create(&temp)?);
        write(&mut out)?;
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&temp, path)?;
        sync_dir(dir)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&temp);
    }
    result
}

/// Makes a rename in `dir` durable (a no-op where directories cannot be opened).
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    match File::open(dir) {
        Ok(d) => d.sync_all().or(Ok(())),
        Err(_) => Ok(()),
    }
}

/// Whether an I/O error means the disk (or the process' file-size limit)
/// has no room: the data is fine, the write can succeed later.
pub fn is_storage_full(e: &io::Error) -> bool {
    matches!(
        e.raw_os_error(),
        Some(libc::ENOSPC) | Some(libc::EDQUOT) | Some(libc::EFBIG)
    ) || e.kind() == io::ErrorKind::StorageFull
}

/// Whether an I/O error means the data directory is read-only.
pub fn is_read_only(e: &io::Error) -> bool {
    e.raw_os_error() == Some(libc::EROFS)
}

/// Free bytes on the filesystem holding `dir` (for the unprivileged user).
pub fn free_space(dir: &Path) -> io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes())
        .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
    // SAFETY: statvfs writes only the struct it is given; the path is a valid C string.
    let mut stats: libc::statvfs = unsafe { std::mem::zeroed() };
    if unsafe { libc::statvfs(path.as_ptr(), &mut stats) } != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(stats.f_bavail as u64 * stats.f_frsize as u64)
}

/// Whether the data directory can take work: writable (a probe file is
/// written, synced and removed) and with at least `min_free` bytes free.
pub fn storage_ready(dir: &Path, min_free: u64) -> Result<(), String> {
    let free = free_space(dir)
        .map_err(|e| format!("cannot read the free space of {}: {e}", dir.display()))?;
    if free < min_free {
        return Err(format!(
            "the data directory {} has {} MB free, below --min-free-space ({} MB)",
            dir.display(),
            free / 1_000_000,
            min_free / 1_000_000
        ));
    }
    let probe = dir.join(format!(".probe.{}", Uuid::new_v4().simple()));
    let written = (|| {
        let mut file = File::create(&probe)?;
        file.write_all(b"probe")?;
        file.sync_all()
    })();
    let _ = fs::remove_file(&probe);
    written.map_err(|e| format!("the data directory {} is not writable: {e}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_atomic_write_leaves_the_whole_file_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a/b/mesh.vtu");
        write_atomically(&path, |w| w.write_all(b"complete")).unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"complete");
        let failed = write_atomically(&path, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("writer failed"))
        });
        assert!(failed.is_err());
        assert_eq!(fs::read(&path).unwrap(), b"complete");
        let names: Vec<_> = fs::read_dir(path.parent().unwrap()).unwrap().collect();
        assert_eq!(names.len(), 1, "no temporary file is left behind");
    }
}
