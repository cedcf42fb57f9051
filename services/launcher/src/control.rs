//! The control channel of a running `backdrive launch`: a Unix socket in the run's IPC folder
//! (`<pipeline.ipc_root>/<run-id>/control.sock`), one JSON request line and one JSON answer
//! line per connection. `backdrive swap estimator` is its client.

use crate::hotswap::SwapRequest;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::Duration;

pub const SOCKET_NAME: &str = "control.sock";

/// A request on the control socket.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case")]
pub enum ControlRequest {
    /// Hot-swap the estimator process.
    Swap {
        stage: String,
        #[serde(default)]
        bin: Option<PathBuf>,
        #[serde(default)]
        set: Vec<String>,
    },
}

/// The launcher's listening side (non-blocking; polled by the supervision loop).
pub struct ControlServer {
    listener: UnixListener,
    path: PathBuf,
}

impl ControlServer {
    pub fn bind(ipc_dir: &Path) -> std::io::Result<ControlServer> {
        let path = ipc_dir.join(SOCKET_NAME);
        let _ = std::fs::remove_file(&path);
        let listener = UnixListener::bind(&path)?;
        listener.set_nonblocking(true)?;
        Ok(ControlServer { listener, path })
    }

    /// Accepts pending connections; returns the swap requests (bad requests are answered
    /// with an error right away).
    pub fn poll(&self) -> Vec<SwapRequest> {
        let mut out = Vec::new();
        while let Ok((stream, _)) = self.listener.accept() {
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
            let mut line = String::new();
            let mut reader = BufReader::new(match stream.try_clone() {
                Ok(s) => s,
                Err(_) => continue,
            });
            let _ = reader.read_line(&mut line);
            let mut stream = stream;
            match serde_json::from_str::<ControlRequest>(line.trim()) {
                Ok(ControlRequest::Swap { stage, bin, set }) if stage == "estimator" => {
                    out.push(SwapRequest { bin, sets: set, reply: Some(stream), scheduled: false });
                }
                Ok(ControlRequest::Swap { stage, .. }) => {
                    let _ = writeln!(
                        stream,
                        "{}",
                        serde_json::json!({"ok": false, "reason": format!("only the estimator can be hot-swapped, not `{stage}`")})
                    );
                }
                Err(e) => {
                    let _ =
                        writeln!(stream, "{}", serde_json::json!({"ok": false, "reason": format!("bad request: {e}")}));
                }
            }
        }
        out
    }
}

impl Drop for ControlServer {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The control sockets of running launchers under `ipc_root` (the ones that accept).
pub fn find_sockets(ipc_root: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(ipc_root)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path().join(SOCKET_NAME))
        .filter(|p| UnixStream::connect(p).is_ok())
        .collect();
    v.sort();
    v
}

/// Sends one request and waits for the answer line.
pub fn call(socket: &Path, req: &ControlRequest, timeout: Duration) -> Result<serde_json::Value, String> {
    let mut s = UnixStream::connect(socket).map_err(|e| format!("cannot connect to {}: {e}", socket.display()))?;
    s.set_read_timeout(Some(timeout)).map_err(|e| e.to_string())?;
    writeln!(s, "{}", serde_json::to_string(req).map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line).map_err(|e| format!("no answer from the launcher: {e}"))?;
    serde_json::from_str(line.trim()).map_err(|e| format!("bad answer from the launcher ({e}): {line}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_swap_request_travels_over_the_socket() {
        let dir = std::env::temp_dir().join(format!("bd-ctl-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let server = ControlServer::bind(&dir).unwrap();
        assert_eq!(find_sockets(&dir.parent().unwrap().join("no-such-root")), Vec::<PathBuf>::new());
        let sock = dir.join(SOCKET_NAME);
        let client = std::thread::spawn(move || {
            let req = ControlRequest::Swap { stage: "estimator".into(), bin: None, set: vec!["estimator.x=1".into()] };
            call(&sock, &req, Duration::from_secs(10))
        });
        let mut got = Vec::new();
        for _ in 0..500 {
            got = server.poll();
            if !got.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].sets, vec!["estimator.x=1".to_string()]);
        let mut reply = got.pop().unwrap().reply.unwrap();
        writeln!(reply, "{}", serde_json::json!({"ok": true})).unwrap();
        drop(reply);
        assert_eq!(client.join().unwrap().unwrap()["ok"], true);
        drop(server);
        assert!(!dir.join(SOCKET_NAME).exists(), "the socket is removed with the server");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
