//! A veth pair with one end in a network namespace of its own, for the layer-2 test and the
//! bench over veth: the master (ethercrab) opens the end left in the caller's namespace, the
//! emulator runs inside the namespace on the other end ([`VethPair::command`]). Names are unique
//! per process and call; everything is deleted on drop (also when a test panics and unwinds).
//! Set-up code: it runs `ip` and allocates.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};

/// Why the veth pair cannot be made here, for a test to print one clear skip line.
#[derive(Debug, thiserror::Error)]
pub enum Unavailable {
    #[error("not root and without CAP_NET_ADMIN + CAP_NET_RAW + CAP_SYS_ADMIN (effective capabilities {0:#x})")]
    NotPrivileged(u64),
    #[error("the `ip` command (iproute2) is not installed")]
    NoIp,
}

/// Why setting the pair up failed although the privileges are there.
#[derive(Debug, thiserror::Error)]
#[error("`ip {args}` failed: {stderr}")]
pub struct SetupError {
    pub args: String,
    pub stderr: String,
}

const CAP_NET_ADMIN: u64 = 1 << 12;
const CAP_NET_RAW: u64 = 1 << 13;
const CAP_SYS_ADMIN: u64 = 1 << 21;

fn effective_caps() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("CapEff:")).and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
        })
        .unwrap_or(0)
}

/// Whether a veth pair and a namespace can be made here: the capabilities (root has them) and
/// `ip` on the PATH.
pub fn available() -> Result<(), Unavailable> {
    let need = CAP_NET_ADMIN | CAP_NET_RAW | CAP_SYS_ADMIN;
    let caps = effective_caps();
    if caps & need != need {
        return Err(Unavailable::NotPrivileged(caps));
    }
    let ip = Command::new("ip").arg("-V").stdout(Stdio::null()).stderr(Stdio::null()).status();
    if !ip.is_ok_and(|s| s.success()) {
        return Err(Unavailable::NoIp);
    }
    Ok(())
}

fn ip(args: &[&str]) -> Result<(), SetupError> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| SetupError { args: args.join(" "), stderr: e.to_string() })?;
    if out.status.success() {
        Ok(())
    } else {
        Err(SetupError { args: args.join(" "), stderr: String::from_utf8_lossy(&out.stderr).trim().to_string() })
    }
}

/// The pair: `master` in the caller's namespace, `subdevice` inside namespace `netns`.
#[derive(Debug)]
pub struct VethPair {
    pub netns: String,
    pub master: String,
    pub subdevice: String,
}

impl VethPair {
    /// Creates namespace and pair, both ends up, IPv6 off on the master end (no router
    /// solicitations on the segment).
    pub fn create() -> Result<Self, SetupError> {
        static N: AtomicU32 = AtomicU32::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        // Interface names are at most 15 bytes: "bdm" + pid + "x" + n fits for pids < 10^9.
        let tag = format!("{}x{n}", std::process::id() % 1_000_000_000);
        let pair =
            VethPair { netns: format!("bd-ecat-{tag}"), master: format!("bdm{tag}"), subdevice: format!("bds{tag}") };
        ip(&["netns", "add", &pair.netns])?;
        // From here on, drop cleans up whatever was made.
        ip(&["link", "add", &pair.master, "type", "veth", "peer", "name", &pair.subdevice, "netns", &pair.netns])?;
        let _ = std::fs::write(format!("/proc/sys/net/ipv6/conf/{}/disable_ipv6", pair.master), "1");
        ip(&["link", "set", &pair.master, "up"])?;
        ip(&["-n", &pair.netns, "link", "set", &pair.subdevice, "up"])?;
        Ok(pair)
    }

    /// `program` to run inside the namespace (`ip netns exec NS program`).
    pub fn command(&self, program: &std::path::Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.netns]).arg(program);
        c
    }

    /// Runs the `ethercat-sim` binary `program` in the namespace on the SubDevice end with this
    /// SM watchdog, and waits (10 s at most) for its ready line: the guard, its pid, and its
    /// further stdout lines.
    pub fn spawn_emulator(
        &self,
        program: &std::path::Path,
        watchdog_ms: u32,
    ) -> (ChildGuard, u32, std::sync::mpsc::Receiver<String>) {
        use std::io::BufRead;
        let mut child = ChildGuard(Some(
            self.command(program)
                .args(["--interface", &self.subdevice, "--watchdog-ms", &watchdog_ms.to_string()])
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .expect("spawn ethercat-sim"),
        ));
        let pid = child.0.as_ref().unwrap().id();
        let (tx, lines) = std::sync::mpsc::channel::<String>();
        let stdout = child.0.as_mut().unwrap().stdout.take().unwrap();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let ready = lines.recv_timeout(std::time::Duration::from_secs(10)).expect("the emulator's ready line");
        assert!(ready.starts_with("ethercat-sim: ready on"), "{ready}");
        (child, pid, lines)
    }
}

impl Drop for VethPair {
    fn drop(&mut self) {
        // Deleting one end deletes both; deleting the namespace would too.
        let _ = ip(&["link", "del", &self.master]);
        let _ = ip(&["netns", "del", &self.netns]);
    }
}

/// A child process killed on drop: SIGTERM, up to 2 s to exit, then SIGKILL.
pub struct ChildGuard(pub Option<std::process::Child>);

impl ChildGuard {
    /// Stops the child (SIGTERM) and returns its output once it exited (SIGKILL after 2 s).
    pub fn stop(&mut self) -> Option<std::process::Output> {
        let mut c = self.0.take()?;
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let t0 = std::time::Instant::now();
        while c.try_wait().ok().flatten().is_none() {
            if t0.elapsed() > std::time::Duration::from_secs(2) {
                let _ = c.kill();
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        c.wait_with_output().ok()
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}
