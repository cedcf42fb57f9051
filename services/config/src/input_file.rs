//! Opening a file a user names (`--config`, `estimator.offset_map`, `joint_b.torque_calibration`,
//! `joint_b.friction_model`, a run folder's `launch.toml`): the one helper every such loader
//! uses ([`open_regular`], [`read_regular`]).
//!
//! Only a regular file is read. A FIFO would block the open (no writer) or the read (a writer
//! that never closes), a character device such as `/dev/zero` never ends, a directory or a
//! socket is no configuration: each is refused with [`InputFileError::NotRegular`] before
//! anything is read. The file is opened with `O_NONBLOCK`, so that opening a FIFO or a device
//! returns at once, then `fstat`ed (the descriptor, not the path again: no window for a
//! swap), and `O_NONBLOCK` is cleared before the first read. A regular file larger than
//! [`MAX_INPUT_FILE_BYTES`] is refused too: every file a loader reads is a few KiB of TOML.

use std::fs::File;
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::os::unix::io::AsRawFd;
use std::path::Path;

/// The largest file [`read_regular`] reads (bytes): 16 MiB, far above any configuration,
/// calibration or model file (a 1024-point offset map is about 40 KiB).
pub const MAX_INPUT_FILE_BYTES: u64 = 16 << 20;

/// Why a user-named file was refused before it was read. It travels inside the returned
/// [`std::io::Error`] (kind `InvalidInput`; [`InputFileError::of`] finds it), so a loader's
/// error that holds an `io::Error` names it unchanged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InputFileError {
    /// Not a regular file: `kind` is what it is ("a FIFO", "a character device", …).
    NotRegular { kind: &'static str },
    /// A regular file of more than `max_bytes`.
    TooLarge { bytes: u64, max_bytes: u64 },
}

impl std::fmt::Display for InputFileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            InputFileError::NotRegular { kind } => write!(f, "not a regular file ({kind}): refused"),
            InputFileError::TooLarge { bytes, max_bytes } => {
                write!(f, "{bytes} bytes, larger than the {max_bytes} bytes a configuration file may have")
            }
        }
    }
}

impl std::error::Error for InputFileError {}

impl InputFileError {
    /// The refusal inside an error of [`open_regular`] or [`read_regular`], if it is one.
    pub fn of(e: &std::io::Error) -> Option<&InputFileError> {
        e.get_ref().and_then(|inner| inner.downcast_ref::<InputFileError>())
    }

    fn into_io(self) -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, self)
    }
}

fn kind_of(t: std::fs::FileType) -> &'static str {
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a file"
    }
}

/// Opens `path` for reading if it is a regular file (symbolic links followed), without ever
/// blocking in the open; anything else is refused with [`InputFileError::NotRegular`].
pub fn open_regular(path: &Path) -> std::io::Result<File> {
    let f = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY).open(path)?;
    let t = f.metadata()?.file_type();
    if !t.is_file() {
        return Err(InputFileError::NotRegular { kind: kind_of(t) }.into_io());
    }
    let fd = f.as_raw_fd();
    // SAFETY: fcntl on a descriptor this function owns; F_GETFL/F_SETFL take no pointers.
    let flags = unsafe { libc::fcntl(fd, libc::F_GETFL) };
    // SAFETY: as above.
    if flags < 0 || unsafe { libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK) } < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(f)
}

/// Reads a regular file of at most `max_bytes` as text ([`open_regular`]).
pub fn read_regular_at_most(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    let f = open_regular(path)?;
    let len = f.metadata()?.len();
    if len > max_bytes {
        return Err(InputFileError::TooLarge { bytes: len, max_bytes }.into_io());
    }
    let mut text = String::with_capacity(len as usize);
    // `take`: a file that grows while it is read stops at the bound too.
    f.take(max_bytes + 1).read_to_string(&mut text)?;
    if text.len() as u64 > max_bytes {
        return Err(InputFileError::TooLarge { bytes: text.len() as u64, max_bytes }.into_io());
    }
    Ok(text)
}

/// Reads a regular file of at most [`MAX_INPUT_FILE_BYTES`] as text: what every loader of a
/// user-named file calls instead of `std::fs::read_to_string`.
pub fn read_regular(path: impl AsRef<Path>) -> std::io::Result<String> {
    read_regular_at_most(path.as_ref(), MAX_INPUT_FILE_BYTES)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refusal(p: &Path) -> InputFileError {
        let e = read_regular(p).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput, "{e}");
        InputFileError::of(&e).unwrap_or_else(|| panic!("{}: {e}", p.display())).clone()
    }

    /// A FIFO without a writer, /dev/zero and a directory are refused at once (a plain
    /// `read_to_string` blocks forever on the first and never ends on the second); a regular
    /// file (and a link to one) is read; one over the bound is refused.
    #[test]
    fn only_a_regular_file_is_read() {
        let dir = std::env::temp_dir().join(format!("backdrive-input-file-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert_eq!(refusal(&fifo), InputFileError::NotRegular { kind: "a FIFO" });
        assert_eq!(refusal(Path::new("/dev/zero")), InputFileError::NotRegular { kind: "a character device" });
        assert_eq!(refusal(&dir), InputFileError::NotRegular { kind: "a directory" });
        let e = read_regular(&fifo).unwrap_err().to_string();
        assert_eq!(e, "not a regular file (a FIFO): refused");
        let file = dir.join("a.toml");
        std::fs::write(&file, "x = 1\n").unwrap();
        assert_eq!(read_regular(&file).unwrap(), "x = 1\n");
        let link = dir.join("link.toml");
        std::os::unix::fs::symlink(&file, &link).unwrap();
        assert_eq!(read_regular(&link).unwrap(), "x = 1\n");
        let e = read_regular_at_most(&file, 3).unwrap_err();
        assert_eq!(InputFileError::of(&e), Some(&InputFileError::TooLarge { bytes: 6, max_bytes: 3 }));
        let e = read_regular(dir.join("none")).unwrap_err();
        assert_eq!((e.kind(), InputFileError::of(&e)), (std::io::ErrorKind::NotFound, None));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
