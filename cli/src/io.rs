//! File access shared by the subcommands: bounded reads, atomic writes, artifact loading.

use std::io::Write;
use std::path::Path;

use steermap::{Artifact, Error, Limits};

/// Reads a file, enforcing `max_file_bytes` (§7) on every kind of file: a regular file is
/// checked by its length before reading, and every read (pipes and devices such as
/// `/dev/zero` included, whose length is unknown) stops after `max_file_bytes + 1` bytes. The
/// buffer grows with what arrives, never to `max_file_bytes` up front.
pub fn read_file(path: &Path, limits: &Limits) -> Result<Vec<u8>, Error> {
    use std::io::Read;
    let io = |e: std::io::Error| Error::io(format!("{}: {e}", path.display()));
    // `more`: the read stopped at the limit, so the file holds at least `len` bytes.
    let too_long = |len: u64, more: bool| {
        Error::limit_exceeded(format!(
            "{}: file is {len}{} bytes, max_file_bytes is {}",
            path.display(),
            if more { "+" } else { "" },
            limits.max_file_bytes
        ))
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if meta.is_file() && meta.len() > limits.max_file_bytes {
        return Err(too_long(meta.len(), false));
    }
    let hint = if meta.is_file() {
        usize::try_from(meta.len()).unwrap_or(0)
    } else {
        0
    };
    let mut out = Vec::with_capacity(hint);
    file.take(limits.max_file_bytes.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(io)?;
    if out.len() as u64 > limits.max_file_bytes {
        return Err(too_long(out.len() as u64, true));
    }
    Ok(out)
}

/// Prefixes an error message with the file it is about.
pub fn in_file(path: &Path, e: Error) -> Error {
    Error::new(e.code(), format!("{}: {}", path.display(), e.message()))
}

/// Reads and validates an artifact with the default limits.
pub fn load_artifact(path: &Path) -> Result<Artifact, Error> {
    let limits = Limits::default();
    let bytes = read_file(path, &limits)?;
    Artifact::from_bytes_with_limits(&bytes, &limits).map_err(|e| in_file(path, e))
}

/// Writes `bytes` to a temporary file next to `path`, syncs it and renames it over `path`.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| Error::io(format!("{}: not a file path", path.display())))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let io = |e: std::io::Error| Error::io(format!("{}: {e}", path.display()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        // Best effort: the temporary file is ours and useless after a failure.
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use std::os::fd::AsRawFd;

    fn small(max_file_bytes: u64) -> Limits {
        Limits {
            max_file_bytes,
            ..Limits::default()
        }
    }

    /// §7: a device or a pipe, whose length is unknown, is read only up to
    /// max_file_bytes + 1 bytes and then refused with `limit_exceeded` (an endless source
    /// such as `/dev/zero` or `yes` would otherwise never stop).
    #[test]
    fn read_file_bounds_pipes_and_devices() {
        let e = read_file(Path::new("/dev/zero"), &small(4096)).unwrap_err();
        assert_eq!(e.code(), steermap::ErrorCode::LimitExceeded);
        assert!(e.message().contains("4097+ bytes"), "{}", e.message());

        // an endless pipe, read through its /proc path as `steermap validate /dev/stdin` would
        let mut child = std::process::Command::new("yes")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let fd = child.stdout.as_ref().unwrap().as_raw_fd();
        let path = format!("/proc/self/fd/{fd}");
        let e = read_file(Path::new(&path), &small(100_000)).unwrap_err();
        assert_eq!(e.code(), steermap::ErrorCode::LimitExceeded);
        assert!(e.message().contains("100001+ bytes"), "{}", e.message());
        child.kill().unwrap();
        child.wait().unwrap();

        // within the limit, a pipe is read to its end
        let mut child = std::process::Command::new("head")
            .args(["-c", "5000", "/dev/zero"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let fd = child.stdout.as_ref().unwrap().as_raw_fd();
        let path = format!("/proc/self/fd/{fd}");
        assert_eq!(
            read_file(Path::new(&path), &small(5000)).unwrap().len(),
            5000
        );
        child.wait().unwrap();

        // a regular file is refused by its length, before reading
        let tmp = std::env::temp_dir().join(format!("steermap-io-test-{}", std::process::id()));
        std::fs::write(&tmp, [0u8; 10]).unwrap();
        let e = read_file(&tmp, &small(9)).unwrap_err();
        assert!(e.message().contains("file is 10 bytes"), "{}", e.message());
        std::fs::remove_file(&tmp).unwrap();
    }
}
