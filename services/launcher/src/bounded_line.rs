//! The one line reader of the control socket (`control.sock`, one JSON line each way): the
//! launcher's reading of a request and every client's reading of the answer (`backdrive
//! swap`, `backdrive monitor`, through [`crate::control::call`]) stop at a bound, so a peer
//! that sends an endless line costs at most that bound in memory, never the line.

use std::io::BufRead;

/// Why no line was read.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    /// More than `max_bytes` before the newline: the rest is not read.
    #[error("a line longer than {max_bytes} bytes: not read")]
    TooLong { max_bytes: usize },
    /// The stream ended before the first byte of a line.
    #[error("closed before a line was sent")]
    Closed,
    #[error("the line is not UTF-8")]
    NotUtf8,
    /// The read failed (a timeout is `WouldBlock`/`TimedOut`).
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Reads one line of at most `max_bytes` (not counting its `\n`, which is consumed and not
/// returned). The end of the stream ends a line as a newline does (as `BufRead::lines`); the end
/// before any byte is [`LineError::Closed`]. A longer line is [`LineError::TooLong`] as soon as
/// byte `max_bytes + 1` is seen: the line is held only up to `max_bytes`, and nothing after the
/// newline is consumed.
pub fn read_line_bounded<R: BufRead + ?Sized>(r: &mut R, max_bytes: usize) -> Result<String, LineError> {
    let mut line = Vec::new();
    let mut seen_any = false;
    loop {
        let buf = match r.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(LineError::Io(e)),
        };
        if buf.is_empty() {
            if !seen_any {
                return Err(LineError::Closed);
            }
            break;
        }
        seen_any = true;
        let newline = buf.iter().position(|&b| b == b'\n');
        let take = newline.unwrap_or(buf.len());
        if line.len() + take > max_bytes {
            return Err(LineError::TooLong { max_bytes });
        }
        line.extend_from_slice(&buf[..take]);
        r.consume(take + newline.is_some() as usize);
        if newline.is_some() {
            break;
        }
    }
    String::from_utf8(line).map_err(|_| LineError::NotUtf8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{BufReader, Read};

    fn read(input: &[u8], max: usize) -> Result<String, LineError> {
        read_line_bounded(&mut BufReader::with_capacity(7, input), max)
    }

    #[test]
    fn a_line_of_exactly_the_bound_is_read() {
        assert_eq!(read(b"0123456789\n", 10).unwrap(), "0123456789");
        assert_eq!(read(b"\n", 0).unwrap(), "");
    }

    #[test]
    fn one_byte_over_the_bound_is_too_long() {
        assert!(matches!(read(b"0123456789a\n", 10), Err(LineError::TooLong { max_bytes: 10 })));
        assert!(matches!(read(b"0123456789a", 10), Err(LineError::TooLong { max_bytes: 10 })));
        assert!(matches!(read(b"x\n", 0), Err(LineError::TooLong { max_bytes: 0 })));
    }

    #[test]
    fn the_end_of_the_stream_ends_a_line_without_newline() {
        assert_eq!(read(b"{\"ok\":true}", 64).unwrap(), "{\"ok\":true}");
        assert_eq!(read(b"0123456789", 10).unwrap(), "0123456789");
    }

    #[test]
    fn the_end_before_any_byte_is_closed() {
        assert!(matches!(read(b"", 10), Err(LineError::Closed)));
    }

    #[test]
    fn nothing_after_the_newline_is_consumed() {
        let mut r = BufReader::with_capacity(4, &b"ab\ncd\n"[..]);
        assert_eq!(read_line_bounded(&mut r, 2).unwrap(), "ab");
        assert_eq!(read_line_bounded(&mut r, 2).unwrap(), "cd");
        assert!(matches!(read_line_bounded(&mut r, 2), Err(LineError::Closed)));
    }

    #[test]
    fn not_utf8_and_read_errors_are_errors() {
        assert!(matches!(read(b"\xff\xfe\n", 10), Err(LineError::NotUtf8)));
        struct Failing;
        impl Read for Failing {
            fn read(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
                Err(std::io::ErrorKind::TimedOut.into())
            }
        }
        let e = read_line_bounded(&mut BufReader::new(Failing), 10).unwrap_err();
        assert!(matches!(e, LineError::Io(ref e) if e.kind() == std::io::ErrorKind::TimedOut), "{e}");
    }

    /// An endless line costs the bound, not the line: reading stops after at most
    /// `max_bytes` + one buffer of the stream.
    #[test]
    fn an_endless_line_is_read_only_up_to_the_bound() {
        let mut endless = BufReader::with_capacity(4096, std::io::repeat(b'x'));
        assert!(matches!(read_line_bounded(&mut endless, 1 << 20), Err(LineError::TooLong { .. })));
    }
}
