//! The control socket's clients bound what they read (issue #25 item 8): a socket that
//! answers one 300 MB line gets `backdrive swap` and `backdrive monitor` a clear error, exit 3
//! (no answer from a running launcher), with their memory bounded, not a 300 MB line read
//! into memory.

use backdrive_e2e::*;
use std::io::{Read, Write};
use std::os::unix::net::UnixListener;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// The answer's length: far beyond any legitimate answer, and beyond what a client could hold
/// under `MAX_RSS_KIB`.
const ANSWER_BYTES: u64 = 300 * 1000 * 1000;

/// A client holding a few MiB for the answer stays well under this peak RSS (the binary alone
/// maps ~10 MiB); the unbounded reader reached 314 MB (`swap`) and 621 MB (`monitor`).
const MAX_RSS_KIB: i64 = 64 * 1024;

/// Serves `sock` in a thread: each connection gets one `ANSWER_BYTES` line of `x`, streamed
/// in 64 KiB writes (never held in memory), until the client hangs up.
fn serve_one_huge_line(sock: &Path) {
    let listener = UnixListener::bind(sock).unwrap();
    std::thread::spawn(move || {
        for s in listener.incoming() {
            let Ok(mut s) = s else { return };
            std::thread::spawn(move || {
                let chunk = vec![b'x'; 64 * 1024];
                let mut sent = 0u64;
                while sent < ANSWER_BYTES {
                    if s.write_all(&chunk).is_err() {
                        return; // the client closed: it stopped reading
                    }
                    sent += chunk.len() as u64;
                }
                let _ = s.write_all(b"\n");
            });
        }
    });
}

/// Runs `backdrive args…` to its end (killed after 120 s: a hang fails the test) and returns
/// its exit code, the start of its stderr and its length and its peak resident set (KiB, from
/// `wait4`'s rusage of that one child).
#[allow(clippy::zombie_processes)] // reaped by wait4 below, which gives its rusage
fn run_client(args: &[&str]) -> (Option<i32>, (String, usize), i64) {
    let mut child = Command::new(backdrive())
        .current_dir(root())
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run backdrive");
    let pid = child.id() as i32;
    let mut err = child.stderr.take().unwrap();
    // Keep the start of stderr; drain the rest (an unbounded client may print the line).
    let reader = std::thread::spawn(move || {
        let (mut kept, mut total, mut buf) = (Vec::new(), 0, vec![0u8; 64 * 1024]);
        while let Ok(n) = err.read(&mut buf) {
            if n == 0 {
                break;
            }
            total += n;
            let room = (4096 - kept.len()).min(n);
            kept.extend_from_slice(&buf[..room]);
        }
        (String::from_utf8_lossy(&kept).into_owned(), total)
    });
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let done2 = done.clone();
    std::thread::spawn(move || {
        std::thread::sleep(Duration::from_secs(120));
        if !done2.load(std::sync::atomic::Ordering::Acquire) {
            send_signal(pid, SIGKILL);
        }
    });
    let mut status = 0;
    // SAFETY: a zeroed rusage and an int, written by wait4 for our own child.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    done.store(true, std::sync::atomic::Ordering::Release);
    assert_eq!(r, pid, "wait4: {}", std::io::Error::last_os_error());
    let code = libc::WIFEXITED(status).then(|| libc::WEXITSTATUS(status));
    (code, reader.join().unwrap(), ru.ru_maxrss)
}

fn assert_refused_bounded(label: &str, (code, (err, err_len), rss_kib): (Option<i32>, (String, usize), i64)) {
    let err: String = err.chars().take(600).collect(); // the start says enough
    eprintln!("{label}: exit {code:?}, peak RSS {rss_kib} KiB: {}", err.trim());
    assert!(err_len < 4096, "{label}: the error does not print the answer: {err_len} bytes: {err}");
    assert!(err.contains("longer than"), "{label}: a clear error: {err}");
    assert_eq!(code, Some(3), "{label}: exit 3, no answer from a running launcher: {err}");
    assert!(rss_kib < MAX_RSS_KIB, "{label}: peak RSS {rss_kib} KiB reading the answer: {err}");
}

#[test]
fn swap_refuses_an_overlong_answer_with_bounded_memory() {
    let dir = tmpdir("client-swap");
    let sock = dir.join("control.sock");
    serve_one_huge_line(&sock);
    let r = run_client(&["swap", "estimator", "--socket", sock.to_str().unwrap()]);
    assert_refused_bounded("backdrive swap", r);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn monitor_refuses_an_overlong_answer_with_bounded_memory() {
    let dir = tmpdir("client-monitor");
    let sock = dir.join("control.sock");
    serve_one_huge_line(&sock);
    let r = run_client(&["monitor", "--socket", sock.to_str().unwrap(), "--frames", "1"]);
    assert_refused_bounded("backdrive monitor", r);
    let _ = std::fs::remove_dir_all(&dir);
}
