//! An independent master against the emulator (issue #30 item 3): SOEM, the most widely used
//! open EtherCAT master, through `pysoem` (PyPI; `.ci/run` installs it), over a veth pair in a
//! network namespace this test creates (`ethercat_sim::netns`): the `ethercat-sim` binary runs
//! inside the namespace on one end, `tests/soem_master.py` on the other. The script prints one
//! JSON line of what SOEM saw; this test asserts on it, with the values of the specifications
//! (ETG.1000.6 abort codes, CiA 402 statuswords, the default PDO mapping's sizes), not of the
//! emulator's code:
//! - `config_init` finds one SubDevice with the emulator's identity and name;
//! - SDO reads and writes, and the aborts a master meets (CSP 0x06090030, read-only
//!   0x06010002, no object 0x06020000, no sub-index 0x06090011, complete access 0x06010000);
//! - SDO information: the object dictionary as SOEM reads it; FoE gets a mailbox error (2);
//! - `config_map`: 5 output and 13 input bytes (18), expected working counter 3;
//! - INIT → PRE-OP → SAFE-OP → OP; the CiA 402 sequence to "operation enabled" in CST;
//! - 2000 cycles, every working counter 3, and the torque moves the joint;
//! - a drive fault (SIGRTMIN+1: statusword fault bit, 0x603F = 0x2310, torque 0, 0x1001 bit 0)
//!   and its reset back to "operation enabled".
//!
//! A second test sends a frame from a locally-administered source MAC (02:00:00:00:00:01) and
//! expects the emulator's answer.
//!
//! Needs root (or CAP_NET_ADMIN + CAP_NET_RAW + CAP_SYS_ADMIN), `ip`, and `python3` with
//! `pysoem`: in CI (`CI` set, as `.ci/run` does) their absence fails the test with the reason;
//! elsewhere it prints one `SKIP` line on the real stderr and passes ([`require`]).

use ethercat_sim::netns::{self, ChildGuard, VethPair};
use ethercat_sim::testing::require;
use ethercat_sim::{sii, wire::RawSocket, ETHERTYPE};
use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Why pysoem cannot be used here, if it cannot.
fn pysoem_missing() -> Option<String> {
    match Command::new("python3").args(["-c", "import pysoem; print(pysoem.__version__)"]).output() {
        Err(e) => Some(format!("python3 cannot be run: {e}")),
        Ok(o) if !o.status.success() => Some(format!(
            "python3 has no pysoem (`python3 -m pip install pysoem==1.1.13`, as .ci/run does): {}",
            String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
        )),
        Ok(_) => None,
    }
}

/// The namespace, the pair and the emulator inside, ready (its stdout lines on `lines`).
fn emulator(what: &str, need_pysoem: bool) -> Option<(VethPair, ChildGuard, u32, mpsc::Receiver<String>)> {
    if let Err(why) = netns::available() {
        require(false, &format!("{what}: {why}"));
        return None;
    }
    if let Some(why) = need_pysoem.then(pysoem_missing).flatten() {
        require(false, &format!("{what}: {why}"));
        return None;
    }
    let pair = VethPair::create().expect("veth pair and namespace");
    let (child, pid, lines) = pair.spawn_emulator(std::path::Path::new(env!("CARGO_BIN_EXE_ethercat-sim")), 1000);
    Some((pair, child, pid, lines))
}

#[test]
fn soem_maps_and_cycles_the_emulator_over_veth() {
    let what = "SOEM (pysoem) ↔ ethercat-sim over a veth pair";
    let Some((pair, mut emu, pid, lines)) = emulator(what, true) else { return };
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/soem_master.py");
    let mut py = Command::new("python3")
        .arg(&script)
        .args([&pair.master, &pid.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the SOEM master");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = py.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = py.kill();
            panic!("the SOEM master did not finish in 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let (mut stdout, mut stderr) = (String::new(), String::new());
    py.stdout.take().unwrap().read_to_string(&mut stdout).unwrap();
    py.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    let out = emu.stop().expect("the emulator's exit");
    assert!(out.status.success(), "ethercat-sim exited with {:?} (a panic is 134)", out.status);
    let stats: Vec<String> = lines.try_iter().collect();
    println!("{stdout}{stderr}{}", stats.join("\n"));
    assert!(status.success(), "the SOEM master failed ({status:?}):\n{stderr}");
    let line = stdout.lines().rev().find(|l| l.starts_with('{')).expect("the SOEM master's JSON line");
    let j: serde_json::Value = serde_json::from_str(line).expect("JSON");
    let int = |k: &str| j[k].as_i64().unwrap_or_else(|| panic!("`{k}` in {line}"));

    assert_eq!(j["errors"], serde_json::json!([]), "every step went through");
    // config_init and the identity (the emulator's default: backdrive_config's).
    let ec = backdrive_config::EthercatConfig::default();
    assert_eq!(int("slaves"), 1);
    assert_eq!(j["identity"]["vendor"].as_i64(), Some(ec.vendor_id as i64));
    assert_eq!(j["identity"]["product"].as_i64(), Some(ec.product_code as i64));
    assert_eq!(j["identity"]["name"].as_str(), Some(sii::DEVICE_NAME));
    // SDO reads and writes.
    assert_eq!(int("device_type"), 0x0002_0192, "CiA 402 servo drive");
    assert_eq!(int("vendor_sdo"), ec.vendor_id as i64);
    assert_eq!(j["device_name"].as_str(), Some(sii::DEVICE_NAME));
    assert_eq!(j["sm_types"], serde_json::json!([4, 1, 2, 3, 4]), "0x1C00: mailbox out, in, outputs, inputs");
    assert_eq!(int("mode_display_sdo"), 10, "CST");
    assert_eq!(int("max_torque"), 1000, "0x6072 written and read back");
    let aborts = &j["aborts"];
    for (k, code) in [
        ("csp", 0x0609_0030i64),
        ("read_only", 0x0601_0002),
        ("no_object", 0x0602_0000),
        ("no_subindex", 0x0609_0011),
        ("complete_access", 0x0601_0000),
    ] {
        assert_eq!(aborts[k].as_i64(), Some(code), "abort `{k}`: {aborts}");
    }
    // SDO information and the mailbox error.
    let od = j["od"].as_object().expect("the object dictionary through SDO information");
    for (index, name) in [("0x1000", "Device type"), ("0x1018", "Identity"), ("0x1c00", "Sync manager type")] {
        assert_eq!(od.get(index).and_then(|v| v.as_str()), Some(name), "{index} in {od:?}");
    }
    let dict = ethercat_sim::coe::Dictionary::new(ec.vendor_id, ec.product_code, 1000);
    let mut all: Vec<String> = dict.entries.iter().map(|e| format!("{:#06x}", e.index)).collect();
    all.dedup();
    assert_eq!(od.keys().cloned().collect::<Vec<_>>(), all, "SOEM read every object");
    assert_eq!(j["foe"]["mailbox_error"].as_i64(), Some(2), "FoE: unsupported protocol ({})", j["foe"]);
    // config_map and the states.
    assert_eq!((int("iomap"), int("outputs"), int("inputs")), (18, 5, 13), "the default mapping");
    assert_eq!(int("expected_wkc"), 3, "outputs written (2) and inputs read (1)");
    assert_eq!(int("safeop"), 4, "SAFE-OP");
    assert_eq!(int("op"), 8, "OP");
    // CiA 402: ready to switch on (xx01 0001), switched on (0011), operation enabled (0111).
    let sw: Vec<i64> = j["statuswords"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap() & 0x6F).collect();
    assert_eq!(sw, [0x21, 0x23, 0x27], "{}", j["statuswords"]);
    assert_eq!(int("mode_display"), 10);
    // 2000 cycles, the working counter every time, and the torque moves the joint.
    assert_eq!(int("cycles"), 2000);
    assert_eq!((int("wkc_min"), int("wkc_max")), (3, 3), "working counter of every cycle");
    assert_eq!(int("torque_actual"), 300, "the drive applies the target (‰)");
    let moved = int("position_last") - int("position_first");
    assert!(moved > 100, "a positive torque turns the motor forward: {moved} counts in 2000 cycles");
    // The drive fault and its reset.
    assert_ne!(int("fault_statusword") & 0x0008, 0, "the statusword's fault bit");
    assert_eq!(int("fault_torque"), 0, "no torque in fault");
    assert_eq!(int("error_code"), 0x2310, "0x603F: the injected fault");
    assert_eq!(int("error_register") & 1, 1, "0x1001: generic error");
    let after: Vec<i64> =
        j["statuswords_after_reset"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap() & 0x6F).collect();
    assert_eq!(after, [0x21, 0x23, 0x27], "back to operation enabled after the reset");
    assert_eq!(int("error_code_after_reset"), 0);
}

/// A master on a NIC whose address has the locally-administered bit (02:00:00:00:00:01) gets
/// its answer (before: taken for the emulator's own reply and ignored).
#[test]
fn a_frame_from_a_locally_administered_mac_is_answered() {
    let what = "a frame from 02:00:00:00:00:01 over a veth pair";
    let Some((pair, _emu, _pid, _lines)) = emulator(what, false) else { return };
    let sock = RawSocket::open(&pair.master).expect("raw socket on the master end");
    let mut f = vec![0xFFu8; 6];
    f.extend_from_slice(&[0x02, 0, 0, 0, 0, 0x01]);
    f.extend_from_slice(&ETHERTYPE.to_be_bytes());
    f.extend_from_slice(&(13u16 | 0x1000).to_le_bytes());
    f.extend_from_slice(&[ethercat_sim::esc::cmd::BRD, 0x5A, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]);
    f.resize(60, 0);
    let mut buf = [0u8; 1514];
    let t0 = Instant::now();
    let mut answered = None;
    'send: for _ in 0..20 {
        sock.send(&f).expect("send");
        while t0.elapsed() < Duration::from_secs(5) {
            match sock.recv(&mut buf, 100).expect("receive") {
                Some(n) if n >= 29 && buf[12..14] == ETHERTYPE.to_be_bytes() && buf[17] == 0x5A => {
                    answered = Some(n);
                    break 'send;
                }
                Some(_) => continue,
                None => break,
            }
        }
    }
    let n = answered.expect("the emulator answers a frame from a locally-administered MAC");
    assert_eq!(n, 60);
    assert_eq!(buf[26], 0x04, "BRD of the ESC type register");
    assert_eq!(u16::from_le_bytes([buf[27], buf[28]]), 1, "one device counted");
}
