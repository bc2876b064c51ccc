//! File formats: recording CSV, setup JSON, pose CSV, pairs CSV, model and
//! report JSON, PLUS sequence files, displacement fields for 3D Slicer;
//! and the atomic write every user file goes through.

pub mod displacement_field;
pub mod model;
pub mod numtext;
pub mod pairs_csv;
pub mod plus;
pub mod pose_csv;
pub mod recording;
pub mod setup;

use std::io::Write;
use std::path::{Path, PathBuf};

/// A file-format error that names the file and, where known, the line.
#[derive(Debug, thiserror::Error)]
#[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct FormatError {
    pub path: PathBuf,
    /// 1-based line number.
    pub line: Option<usize>,
    pub message: String,
}

impl FormatError {
    pub fn new(path: &Path, line: Option<usize>, message: impl Into<String>) -> Self {
        Self {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }
}

/// Reads lines out of a large reused buffer (no allocation per line): the
/// fast path of the CSV readers. A line handed out is complete; rows
/// already in the buffer are handed out before the input is read again (so
/// a pipe's rows flow as they come).
pub struct LineReader<R> {
    input: R,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    eof: bool,
}

/// Longest line a CSV reader accepts (a file without line breaks is not a
/// CSV, and must not grow the buffer without bound).
pub const MAX_LINE_BYTES: usize = 1 << 20;

impl<R: std::io::Read> LineReader<R> {
    /// A reader with a buffer of `capacity` bytes (grown up to
    /// [`MAX_LINE_BYTES`] for a longer line).
    pub fn new(input: R, capacity: usize) -> Self {
        Self {
            input,
            buf: vec![0; capacity.max(64)],
            start: 0,
            end: 0,
            eof: false,
        }
    }

    /// The next line without its line break, or `None` at the end.
    pub fn next_line(&mut self) -> std::io::Result<Option<&[u8]>> {
        loop {
            if let Some(k) = memchr::memchr(b'\n', &self.buf[self.start..self.end]) {
                let line = self.start..self.start + k;
                self.start += k + 1;
                return Ok(Some(&self.buf[line]));
            }
            if self.eof {
                if self.start < self.end {
                    let line = self.start..self.end;
                    self.start = self.end;
                    return Ok(Some(&self.buf[line]));
                }
                return Ok(None);
            }
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            if self.end == self.buf.len() {
                if self.buf.len() >= MAX_LINE_BYTES {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidData,
                        format!("line longer than {MAX_LINE_BYTES} bytes"),
                    ));
                }
                let n = (self.buf.len() * 2).min(MAX_LINE_BYTES);
                self.buf.resize(n, 0);
            }
            let n = loop {
                match self.input.read(&mut self.buf[self.end..]) {
                    Ok(n) => break n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => return Err(e),
                }
            };
            if n == 0 {
                self.eof = true;
            } else {
                self.end += n;
            }
        }
    }
}

impl<R> LineReader<R> {
    /// The input and the bytes read from it but not yet handed out.
    pub fn into_parts(self) -> (R, Vec<u8>) {
        let mut buf = self.buf;
        buf.truncate(self.end);
        buf.drain(..self.start);
        (self.input, buf)
    }
}

/// Reads a text input in blocks of whole lines (each ends at a line break,
/// but the last, which ends where the input does), for parsing blocks on
/// several threads. Reads go straight into the caller's buffer; only the
/// partial line at a block's end is copied, to start the next block.
pub struct BlockReader<R> {
    input: R,
    carry: Vec<u8>,
    eof: bool,
}

impl<R: std::io::Read> BlockReader<R> {
    /// Blocks of `input`, starting with the bytes `pending` (e.g. the rest
    /// of a [`LineReader`]'s buffer after a header).
    pub fn new(input: R, pending: Vec<u8>) -> Self {
        Self {
            input,
            carry: pending,
            eof: false,
        }
    }

    /// Fill the start of `block` with whole lines: at least `target` bytes
    /// where the input holds that much more, fewer at its end; returns
    /// their length (0: the input is exhausted). `block` is scratch space
    /// beyond that (grown when needed, never cleared: reused buffers cost
    /// nothing). On an error (a read failed, or a line is longer than
    /// [`MAX_LINE_BYTES`]: `InvalidData`), the length of the complete lines
    /// before the failing one comes with it, and the reader ends.
    pub fn next_block(
        &mut self,
        block: &mut Vec<u8>,
        target: usize,
    ) -> Result<usize, (usize, std::io::Error)> {
        let target = target.max(1);
        let mut filled = self.carry.len();
        if block.len() < filled {
            block.resize(filled, 0);
        }
        block[..filled].copy_from_slice(&self.carry);
        self.carry.clear();
        loop {
            if self.eof {
                return Ok(filled);
            }
            let line_end = memchr::memrchr(b'\n', &block[..filled]).map_or(0, |k| k + 1);
            if filled >= target && line_end > 0 {
                self.carry.extend_from_slice(&block[line_end..filled]);
                return Ok(line_end);
            }
            if filled - line_end > MAX_LINE_BYTES {
                self.eof = true;
                let e = std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("line longer than {MAX_LINE_BYTES} bytes"),
                );
                return Err((line_end, e));
            }
            let want = filled + target.max(64 * 1024);
            if block.len() < want {
                block.resize(want, 0);
            }
            let n = loop {
                match self.input.read(&mut block[filled..]) {
                    Ok(n) => break n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => {
                        self.eof = true;
                        return Err((line_end, e));
                    }
                }
            };
            filled += n;
            self.eof = n == 0;
        }
    }
}

/// A whole file's bytes, like `std::fs::read`, but read into memory the
/// kernel may back with 2 MB pages (Linux, large files): a 36 MB recording
/// then takes a few dozen page faults instead of 9,000.
pub(crate) fn read_whole(path: &Path) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let len = file.metadata().map_or(0, |m| m.len());
    let mut bytes = Vec::new();
    usize::try_from(len)
        .ok()
        .and_then(|n| bytes.try_reserve_exact(n.saturating_add(1)).ok())
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::OutOfMemory,
                format!("{len} bytes do not fit in memory"),
            )
        })?;
    advise_huge_pages(&mut bytes);
    file.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Ask for transparent huge pages over a large buffer's (untouched)
/// capacity; only a hint.
pub(crate) fn advise_huge_pages(buf: &mut Vec<u8>) {
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let (start, cap) = (buf.as_mut_ptr() as usize, buf.capacity());
        if cap < 4 * HUGE {
            return;
        }
        let first = start.next_multiple_of(HUGE);
        let end = (start + cap) / HUGE * HUGE;
        if end > first {
            // SAFETY: the range lies inside the Vec's own allocation (page
            // aligned, within its capacity); madvise changes no contents,
            // only how the kernel backs the pages.
            let _ = unsafe { libc::madvise(first as *mut libc::c_void, end - first, libc::MADV_HUGEPAGE) };
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = buf;
}

/// Hidden temporary name next to `path` (same directory, so the final
/// rename never crosses file systems): `.NAME.<tag>-<pid>`.
fn sibling(path: &Path, tag: &str) -> std::io::Result<PathBuf> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "path has no file name"))?;
    Ok(dir.join(format!(
        ".{}.{tag}-{}",
        name.to_string_lossy(),
        std::process::id()
    )))
}

/// Bytes a writer gathers before a `write` call. Writes at least this
/// large go to the file directly, not through the buffer: writers that
/// format blocks themselves (`emcal correct`: ~150 KB per block) are not
/// copied once more (with a 1 MB buffer, that copy was 1% of `correct`).
const WRITE_BUFFER_BYTES: usize = 64 << 10;

/// Create `tmp`, let `write` fill it through a buffer, flush and sync.
fn write_temp(tmp: &Path, write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>) -> std::io::Result<()> {
    let file = std::fs::File::create(tmp)?;
    std::thread::scope(|scope| {
        let mut w = std::io::BufWriter::with_capacity(WRITE_BUFFER_BYTES, SyncingFile::new(file, scope));
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.finish()
    })
}

/// Bytes written between two background syncs.
const SYNC_EVERY_BYTES: u64 = 16 << 20;

/// A file being written whose data a second thread syncs to disk while it
/// is written, every 16 MB, so that the final sync waits only for the last
/// part, not for the whole file, and the disk works while the program
/// still computes. (`emcal correct` with a 150 MB output: the final sync
/// took 100-140 ms of a 0.6 s run; measured on ext4 in a VM.) Small files
/// never start the thread.
struct SyncingFile<'scope> {
    file: std::fs::File,
    written: u64,
    synced_at: u64,
    scope: &'scope std::thread::Scope<'scope, 'static>,
    /// Wakes the syncing thread (one pending request at most).
    wake: Option<std::sync::mpsc::SyncSender<()>>,
    syncer: Option<std::thread::ScopedJoinHandle<'scope, std::io::Result<()>>>,
}

impl<'scope> SyncingFile<'scope> {
    fn new(file: std::fs::File, scope: &'scope std::thread::Scope<'scope, 'static>) -> Self {
        Self {
            file,
            written: 0,
            synced_at: 0,
            scope,
            wake: None,
            syncer: None,
        }
    }

    fn request_sync(&mut self) -> std::io::Result<()> {
        if self.wake.is_none() {
            let file = self.file.try_clone()?;
            let (tx, rx) = std::sync::mpsc::sync_channel::<()>(1);
            self.syncer = Some(self.scope.spawn(move || {
                while rx.recv().is_ok() {
                    file.sync_data()?;
                }
                Ok(())
            }));
            self.wake = Some(tx);
        }
        if let Some(tx) = &self.wake {
            // (a sync already asked for covers this data too)
            let _ = tx.try_send(());
        }
        self.synced_at = self.written;
        Ok(())
    }

    /// Stop the syncing thread and sync the whole file.
    fn finish(mut self) -> std::io::Result<()> {
        self.wake = None;
        if let Some(h) = self.syncer.take() {
            h.join()
                .map_err(|_| std::io::Error::other("the syncing thread stopped"))??;
        }
        self.file.sync_all()
    }
}

impl Write for SyncingFile<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.written += n as u64;
        if self.written - self.synced_at >= SYNC_EVERY_BYTES {
            self.request_sync()?;
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Write a file atomically: write a temporary file next to `path`, flush
/// and sync it, then rename it over `path`. Readers see the old or the new
/// content, never a half-written file. The temporary file is removed on any
/// error, and also when the process is stopped by SIGINT or SIGTERM while
/// writing (see [`TempFile`]); only SIGKILL or a power cut can leave one
/// (a hidden `.NAME.tmp-PID`, never in place of `path`).
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let tmp = TempFile::new(sibling(path, "tmp")?);
    write_temp(tmp.path(), write)?;
    std::fs::rename(tmp.path(), path)?;
    tmp.keep();
    Ok(())
}

/// [`write_atomic`] for a writer that creates its file itself, by path
/// (`create` gets the temporary path: a hidden sibling of `path`); the
/// file is then synced and renamed over `path`.
pub fn write_atomic_by_path(
    path: &Path,
    create: impl FnOnce(&Path) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let tmp = TempFile::new(sibling(path, "tmp")?);
    create(tmp.path())?;
    std::fs::File::open(tmp.path())?.sync_all()?;
    std::fs::rename(tmp.path(), path)?;
    tmp.keep();
    Ok(())
}

/// Write several files so that either all of them get their new content or
/// none changes (e.g. a model and its report): every content goes to its
/// own synced temporary file first; only then are they renamed into place,
/// and if one rename fails, the files already renamed get their old content
/// back (or are removed, if they did not exist before).
pub fn write_all_or_nothing(files: &[(&Path, &[u8])]) -> std::io::Result<()> {
    let mut temps = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        let tmp = TempFile::new(sibling(path, "tmp")?);
        write_temp(tmp.path(), |w| w.write_all(bytes))?;
        temps.push(tmp);
    }
    // Keep the old contents under a second name until every rename is done.
    let mut backups: Vec<Option<TempFile>> = Vec::with_capacity(files.len());
    for (path, _) in files {
        if path.exists() {
            let b = TempFile::new(sibling(path, "old")?);
            let _ = std::fs::remove_file(b.path());
            if std::fs::hard_link(path, b.path()).is_err() {
                std::fs::copy(path, b.path())?;
            }
            backups.push(Some(b));
        } else {
            backups.push(None);
        }
    }
    for (k, ((path, _), tmp)) in files.iter().zip(&temps).enumerate() {
        if let Err(e) = std::fs::rename(tmp.path(), path) {
            // Undo the renames done so far.
            for ((done, _), backup) in files.iter().zip(&backups).take(k) {
                let _ = match backup {
                    Some(b) => std::fs::rename(b.path(), done),
                    None => std::fs::remove_file(done),
                };
            }
            return Err(e);
        }
    }
    for t in temps {
        t.keep();
    }
    Ok(())
}

/// A temporary file (or empty directory) removed when dropped, unless
/// [`TempFile::keep`] was called; while it exists, SIGINT, SIGTERM and
/// SIGHUP remove it before the process
/// dies (on Unix; a handler is installed on first use where the signal still
/// has its default action, so programs with their own handler keep it).
pub struct TempFile {
    path: PathBuf,
    slot: Option<usize>,
}

impl TempFile {
    /// Register `path` (the file need not exist yet).
    pub fn new(path: PathBuf) -> Self {
        let slot = signal_cleanup::register(&path);
        Self { path, slot }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file was renamed away or is wanted: do not remove it.
    pub fn keep(mut self) {
        if let Some(s) = self.slot.take() {
            signal_cleanup::unregister(s);
        }
        self.path = PathBuf::new();
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if let Some(s) = self.slot.take() {
            signal_cleanup::unregister(s);
        }
        if !self.path.as_os_str().is_empty() && std::fs::remove_file(&self.path).is_err() {
            let _ = std::fs::remove_dir(&self.path);
        }
    }
}

/// The signal side of [`TempFile`]: a fixed table of C strings the handler
/// unlinks (both `unlink` and re-raising are async-signal-safe; the handler
/// takes no lock and allocates nothing).
#[cfg(unix)]
mod signal_cleanup {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    use std::path::Path;
    use std::sync::Once;
    use std::sync::atomic::{AtomicBool, AtomicPtr, Ordering};

    const SLOTS: usize = 64;
    static PATHS: [AtomicPtr<libc::c_char>; SLOTS] = [const { AtomicPtr::new(std::ptr::null_mut()) }; SLOTS];
    /// Set by the handler before it reads the table: a slot emptied after
    /// that is not freed (the handler may still be using its string).
    static HANDLING: AtomicBool = AtomicBool::new(false);
    static INSTALL: Once = Once::new();

    extern "C" fn on_signal(sig: libc::c_int) {
        HANDLING.store(true, Ordering::SeqCst);
        // files first, then (empty by then) directories
        for remove in [libc::unlink, libc::rmdir] {
            for slot in &PATHS {
                let p = slot.load(Ordering::SeqCst);
                if !p.is_null() {
                    // SAFETY: `p` came from `CString::into_raw` and is not freed while HANDLING is set.
                    unsafe {
                        remove(p);
                    }
                }
            }
        }
        // SAFETY: restoring the default action and re-raising are async-signal-safe;
        // the process then ends as it would have without this handler.
        unsafe {
            libc::signal(sig, libc::SIG_DFL);
            libc::raise(sig);
        }
    }

    fn install() {
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            // SAFETY: plain sigaction calls on a zeroed struct; the handler is async-signal-safe.
            unsafe {
                let mut old: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(sig, std::ptr::null(), &mut old) != 0 || old.sa_sigaction != libc::SIG_DFL
                {
                    continue;
                }
                let mut new: libc::sigaction = std::mem::zeroed();
                new.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
                libc::sigemptyset(&mut new.sa_mask);
                libc::sigaction(sig, &new, std::ptr::null_mut());
            }
        }
    }

    pub fn register(path: &Path) -> Option<usize> {
        INSTALL.call_once(install);
        let c = CString::new(path.as_os_str().as_bytes()).ok()?;
        let raw = c.into_raw();
        for (i, slot) in PATHS.iter().enumerate() {
            if slot
                .compare_exchange(std::ptr::null_mut(), raw, Ordering::SeqCst, Ordering::SeqCst)
                .is_ok()
            {
                return Some(i);
            }
        }
        // table full: not registered (still removed on errors and drop)
        // SAFETY: `raw` came from `into_raw` above and was not shared.
        drop(unsafe { CString::from_raw(raw) });
        None
    }

    pub fn unregister(i: usize) {
        let p = PATHS[i].swap(std::ptr::null_mut(), Ordering::SeqCst);
        if !p.is_null() && !HANDLING.load(Ordering::SeqCst) {
            // SAFETY: `p` came from `into_raw` in `register`; the slot no longer holds it
            // and no handler has started reading the table.
            drop(unsafe { CString::from_raw(p) });
        }
    }
}

#[cfg(not(unix))]
mod signal_cleanup {
    pub fn register(_: &std::path::Path) -> Option<usize> {
        None
    }
    pub fn unregister(_: usize) {}
}

/// Refuse to replace an existing file unless `force`: recordings and other
/// outputs are never overwritten by accident.
pub fn refuse_existing(path: &Path, force: bool, what: &str) -> std::io::Result<()> {
    if !force && std::fs::symlink_metadata(path).is_ok() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            format!(
                "{} already exists; emcal does not overwrite {what} (choose another name, or pass --force to replace it)",
                path.display()
            ),
        ));
    }
    Ok(())
}

/// Whether two paths name the same existing file (after following links).
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.json");
        std::fs::write(&p, "old").unwrap();
        write_atomic(&p, |w| w.write_all(b"new")).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        // a failing writer keeps the old content
        let err = write_atomic(&p, |_| Err(std::io::Error::other("boom")));
        assert!(err.is_err());
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn all_or_nothing_restores_the_first_file_when_the_second_rename_fails() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("model.json");
        let b = dir.path().join("report.json");
        std::fs::write(&a, "old model").unwrap();
        // a directory in the way: its temp file is written, the rename fails
        std::fs::create_dir(&b).unwrap();
        std::fs::write(b.join("inside"), "x").unwrap();
        let err = write_all_or_nothing(&[(&a, b"new model"), (&b, b"new report")]);
        assert!(err.is_err());
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "old model");
        // a file that did not exist before is removed again
        let c = dir.path().join("fresh.json");
        assert!(write_all_or_nothing(&[(&c, b"1"), (&b, b"2")]).is_err());
        assert!(!c.exists());
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        // and both succeed together
        std::fs::remove_dir_all(&b).unwrap();
        write_all_or_nothing(&[(&a, b"m2"), (&b, b"r2")]).unwrap();
        assert_eq!(std::fs::read_to_string(&a).unwrap(), "m2");
        assert_eq!(std::fs::read_to_string(&b).unwrap(), "r2");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }
}
