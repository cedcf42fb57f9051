//! Printing that never stops a process: `std`'s `print!`/`eprintln!` panic when the write
//! fails (`backdrive launch | head -1` closes stdout; EPIPE), which would abort a launcher
//! in the middle of a run. These macros write and ignore the error: a message that cannot be
//! shown is lost, the run is not. Use them everywhere outside tests.

/// The one body of the four macros below: `std::$how!` (`write` or `writeln`) to
/// `std::io::$stream()` (`stdout` or `stderr`), the result ignored.
#[doc(hidden)]
#[macro_export]
macro_rules! __write_ignoring_errors {
    ($how:ident, $stream:ident, $($t:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::$how!(::std::io::$stream(), $($t)*);
    }};
}

/// `print!` that ignores a failed write.
#[macro_export]
macro_rules! out {
    ($($t:tt)*) => { $crate::__write_ignoring_errors!(write, stdout, $($t)*) };
}

/// `println!` that ignores a failed write.
#[macro_export]
macro_rules! outln {
    ($($t:tt)*) => { $crate::__write_ignoring_errors!(writeln, stdout, $($t)*) };
}

/// `eprint!` that ignores a failed write.
#[macro_export]
macro_rules! elog {
    ($($t:tt)*) => { $crate::__write_ignoring_errors!(write, stderr, $($t)*) };
}

/// `eprintln!` that ignores a failed write.
#[macro_export]
macro_rules! elogln {
    ($($t:tt)*) => { $crate::__write_ignoring_errors!(writeln, stderr, $($t)*) };
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_macros_format_like_std() {
        crate::out!("{}", "");
        crate::outln!("{} {:>3}", "a", 1);
        crate::elog!("");
        crate::elogln!();
        crate::elogln!("x = {}", 2);
    }
}
