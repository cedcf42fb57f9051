//! The launcher's side of `backdrive monitor`: samples the live view each process keeps in
//! its heartbeat page ([`backdrive_rt::live`]) off the real-time path, and builds the
//! [`Snapshot`] the control socket answers to a `status` request.
//!
//! Sampling is the supervision loop's: every [`SAMPLE_EVERY`] a copy of each process's live
//! block (about 2 KiB of loads) into a ring of the last second, every [`TREND_EVERY`] the
//! plant's angle and torque for the trends. The stages do nothing for it beyond their few
//! stores per cycle, whether a monitor is attached or not.

use crate::hotswap::Swapper;
use crate::supervisor::Pipeline;
use backdrive_config::{ClockMode, LaunchConfig};
use backdrive_monitor::{Percentiles, PlantView, Snapshot, StageView};
use backdrive_rt::live::{LivePercentiles, LiveReading};
use backdrive_types::StageId;
use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// How often each process's live block is copied (and the snapshot rebuilt).
pub const SAMPLE_EVERY: Duration = Duration::from_millis(100);
/// How often the plant's angle and torque are sampled for the trends.
pub const TREND_EVERY: Duration = Duration::from_millis(20);
/// Trend samples kept (10 s at [`TREND_EVERY`]).
pub const TREND_LEN: usize = 500;
/// The window of the "last second" figures.
const WINDOW: Duration = Duration::from_secs(1);

pub use crate::control::SharedSnapshot;

/// The sampler; owned by the supervision loop.
pub struct LiveBoard {
    shared: SharedSnapshot,
    started: Instant,
    next_sample: Instant,
    next_trend: Instant,
    /// Per process (stats name): the readings of the last second and a bit, oldest first.
    rings: HashMap<String, VecDeque<LiveReading>>,
    angle_rad: VecDeque<f64>,
    torque_nm: VecDeque<f64>,
    run_dir: String,
    clock: &'static str,
    period_us: u64,
    cores: HashMap<StageId, Option<usize>>,
}

fn percentiles(p: LivePercentiles) -> Percentiles {
    Percentiles { count: p.count, p50_ns: p.p50_ns, p99_ns: p.p99_ns, max_ns: p.max_ns }
}

impl LiveBoard {
    pub fn new(cfg: &LaunchConfig, run_dir: &std::path::Path, shared: SharedSnapshot) -> Self {
        let now = Instant::now();
        LiveBoard {
            shared,
            started: now,
            next_sample: now,
            next_trend: now,
            rings: HashMap::new(),
            angle_rad: VecDeque::with_capacity(TREND_LEN),
            torque_nm: VecDeque::with_capacity(TREND_LEN),
            run_dir: run_dir.display().to_string(),
            clock: if cfg.pipeline.clock == ClockMode::Sim { "sim" } else { "realtime" },
            period_us: cfg.pipeline.period_us as u64,
            cores: StageId::ALL.iter().map(|id| (*id, cfg.stages.get(*id).core)).collect(),
        }
    }

    /// One step, from the supervision loop (cheap when nothing is due).
    pub fn tick(&mut self, pipe: &Pipeline, swapper: Option<&Swapper>) {
        let now = Instant::now();
        if now >= self.next_trend {
            self.next_trend = now + TREND_EVERY;
            let plant = pipe.procs.iter().find(|p| p.id == StageId::Plant && p.exit.is_none());
            if let Some(hb) = plant.and_then(|p| p.heartbeat.as_ref()) {
                use std::sync::atomic::Ordering::Relaxed;
                let live = hb.live();
                push(&mut self.angle_rad, f64::from_bits(live.angle_rad_bits.load(Relaxed)));
                push(&mut self.torque_nm, f64::from_bits(live.torque_nm_bits.load(Relaxed)));
            }
        }
        if now < self.next_sample {
            return;
        }
        self.next_sample = now + SAMPLE_EVERY;
        let at_ns = backdrive_rt::clock::now_ns();
        let mut stages = Vec::new();
        let mut plant = None;
        for p in &pipe.procs {
            let name = p.stats_name();
            let Some(hb) = &p.heartbeat else { continue };
            if p.exit.is_some() {
                self.rings.remove(&name);
                continue;
            }
            let r = hb.read_live(at_ns);
            let ring = self.rings.entry(name.clone()).or_default();
            ring.push_back(r);
            // keep the newest reading at least WINDOW older than the newest one, and no older
            while ring.len() > 2 && ring[1].at_ns + (WINDOW.as_nanos() as u64) <= at_ns {
                ring.pop_front();
            }
            let (first, last) = (&ring[0], &ring[ring.len() - 1]);
            if p.id == StageId::Plant {
                plant = Some(PlantView {
                    observed_misses: last.plant_observed_misses,
                    watchdog_trips: last.watchdog_trips,
                });
            }
            stages.push(StageView {
                name,
                pid: p.pid,
                core: self.cores.get(&p.id).copied().flatten(),
                loop_cpu: last.loop_cpu,
                priority: last.priority,
                cycles: last.cycles,
                wakeup_last_s: last.since(first).map(percentiles),
                wakeup_since_start: last.since_start().map(percentiles),
                missed_releases: last.missed_releases,
                stale_inputs: last.stale_inputs,
                state: if p.retiring { "retiring".into() } else { "running".into() },
            });
        }
        let snap = Snapshot {
            launcher_pid: std::process::id(),
            run_dir: self.run_dir.clone(),
            clock: self.clock.into(),
            period_us: self.period_us,
            uptime_s: self.started.elapsed().as_secs_f64(),
            stages,
            plant,
            swap: swapper.map(|s| s.monitor_view()),
            angle_rad: self.angle_rad.iter().copied().collect(),
            torque_nm: self.torque_nm.iter().copied().collect(),
            trend_period_ms: TREND_EVERY.as_millis() as u64,
        };
        if let Ok(mut g) = self.shared.lock() {
            *g = Some(snap);
        }
    }
}

fn push(v: &mut VecDeque<f64>, x: f64) {
    if v.len() == TREND_LEN {
        v.pop_front();
    }
    v.push_back(x);
}
