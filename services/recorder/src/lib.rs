//! recorder: the non-real-time process that writes `trace.csv`, one row per control cycle,
//! from the plant's truth topic. It runs at SCHED_OTHER and never touches an RT loop; the
//! plant publishes into a deep lossless queue (and, on the simulated clock, waits for it).

use backdrive_rt::child::RunContext;
use backdrive_rt::ipc::{Ipc, Qos, Sub};
use backdrive_rt::signals;
use backdrive_rt::stage::SUPERVISION_TIMEOUT;
use backdrive_types::{topic, PlantTruth};
use std::io::Write;

/// Column header of `trace.csv`. `flags` are the plant's bits of the cycle (`MISSED`,
/// `WATCHDOG`) with the applied command's, `cmd_flags` the applied command's own, `est_flags`
/// those of the estimate behind the applied command: `TORQUE_DISAGREE`, `TORQUE_UNTRUSTED` and
/// the sensor-reader's `FAULT_RATE` / `FAULT_RANGE` / `FAULT_NAN` of a refused sample (the
/// controller keeps them on its held and safe outputs), see `backdrive_types::flags`.
pub const HEADER: &str =
    "t_s,ref_rad,theta_m_rad,theta_l_rad,omega_m_rad_s,tau_m_nm,tau_t_nm,tau_f_hat_nm,tau_ext_nm,tau_g_nm,tau_f_nm,tau_t_meas_nm,omega_l_rad_s,e_v,cmd_diag0,cmd_diag1,cmd_diag2,cmd_diag3,cycle,cmd_cycle,flags,cmd_flags,cmd_generation,est_flags";

/// One CSV row (shortest round-trip float formatting: deterministic).
pub fn row(t: &PlantTruth, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        t.t_s,
        t.ref_rad,
        t.theta_m_rad,
        t.theta_l_rad,
        t.omega_m_rad_s,
        t.tau_m_nm,
        t.tau_t_nm,
        t.tau_f_hat_nm,
        t.tau_ext_nm,
        t.tau_g_nm,
        t.tau_f_nm,
        t.tau_t_meas_nm,
        t.omega_l_rad_s,
        t.e_v,
        t.cmd_diag[0],
        t.cmd_diag[1],
        t.cmd_diag[2],
        t.cmd_diag[3],
        t.header.cycle,
        t.cmd_cycle,
        t.header.flags,
        t.cmd_flags,
        t.cmd_generation,
        t.est_flags
    )
}

/// The recorder process.
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    let ipc = Ipc::new("recorder", &ctx.iceoryx2_toml).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let mut sub: Sub<PlantTruth> = ipc
        .subscriber(topic::TRUTH, Qos::Trace { depth: backdrive_rt::ipc::TRACE_DEPTH, block_when_full: false })
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let path = ctx.run_dir.join("trace.csv");
    let file = std::fs::File::create(&path).unwrap_or_else(|e| ctx.fail(&format!("{}: {e}", path.display())));
    let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
    let _ = writeln!(w, "{HEADER}");
    if let Some(c) = ctx.config.stages.recorder.core {
        let _ = backdrive_rt::rtsetup::set_affinity(c);
    }
    ctx.ready(&Default::default());
    let _ = ctx.await_start();
    let heartbeat = backdrive_rt::heartbeat::Heartbeat::from_env();
    let (mut rows, mut gaps, mut last): (u64, u64, Option<u64>) = (0, 0, None);
    // The first write error (a full disk, a quota): the trace is incomplete from there on, and
    // the report says so (the run is not OK).
    let mut write_error: Option<String> = None;
    let mut drain = |sub: &Sub<PlantTruth>, w: &mut std::io::BufWriter<std::fs::File>| {
        while let Some(t) = sub.next() {
            if last.is_some_and(|l| t.header.cycle != l + 1) {
                gaps += 1;
            }
            last = Some(t.header.cycle);
            if let Err(e) = row(&t, w) {
                write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
            }
            rows += 1;
        }
        last
    };
    while !signals::stop_requested() {
        let newest = drain(&sub, &mut w);
        // Progress is rows written: on the simulated clock a stalled pipeline stalls the
        // recorder too, and the launcher's progress check sees no one advance.
        if let (Some(hb), Some(c)) = (&heartbeat, newest) {
            hb.cycle_done(c, true);
        }
        sub.wait(SUPERVISION_TIMEOUT);
    }
    drain(&sub, &mut w);
    if let Err(e) = w.flush().and_then(|_| w.get_ref().sync_all()) {
        write_error.get_or_insert_with(|| format!("{}: {e}", path.display()));
    }
    if let Some(e) = &write_error {
        backdrive_rt::elogln!("recorder: the trace is incomplete: cannot write {e}");
    }
    let stats = backdrive_rt::stats::StageStats {
        stage: "recorder".into(),
        pid: std::process::id(),
        core: ctx.config.stages.recorder.core,
        extra: serde_json::json!({"rows": rows, "gaps": gaps, "last_cycle": last, "write_error": write_error}),
        ..Default::default()
    };
    ctx.write_stats(&stats, &[]);
    std::process::exit(0);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_has_every_column() {
        let mut buf = Vec::new();
        row(&PlantTruth { t_s: 0.5, theta_m_rad: 1.25, ..Default::default() }, &mut buf).unwrap();
        let s = String::from_utf8(buf).unwrap();
        assert_eq!(s.trim().split(',').count(), HEADER.split(',').count());
        assert!(s.starts_with("0.5,0,1.25,"));
    }
}
