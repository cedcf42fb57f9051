//! A stand-in for an estimator of another build whose samples have another layout: started as
//! `<bin> stage estimator --run-dir DIR` (the stage protocol of `backdrive_rt::child`), it
//! opens the sensor topic with a `SensorRegisters` of one more field, as a build with a changed
//! struct would. The topic exists with this build's layout, so the open fails and the process
//! reports the refusal (`BACKDRIVE FAIL …`, the rebuild message) and exits 3.
//! `tests/replay.rs` runs it through `backdrive replay --bin`.

use backdrive_rt::child::{RunContext, StageArgs};
use backdrive_rt::ipc::{Ipc, Qos, Sample, Sub};
use backdrive_types::{CycleHeader, StageId};

backdrive_types::sample_type! {
    /// The sensor sample of the other build: a field more than this build's.
    pub struct SensorRegisters (abi 1) {
        pub header: CycleHeader,
        pub sampled_ns: u64,
        pub motor_encoder_counts: i64,
        pub te_incremental_counts: i64,
        pub te_absolute_counts: i64,
        pub aux_counts: [i64; 4],
        pub theta_m_rad: f64,
        pub tau_t_inc_nm: f64,
        pub tau_t_abs_nm: f64,
        pub aux_si: [f64; 4],
        pub new_field_rad: f64,
    }
}

impl Sample for SensorRegisters {
    const TYPE_NAME: &'static str = SensorRegisters::TYPE_NAME;
    fn header(&self) -> &CycleHeader {
        &self.header
    }
    fn header_mut(&mut self) -> &mut CycleHeader {
        &mut self.header
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let run_dir = args.iter().position(|a| a == "--run-dir").and_then(|i| args.get(i + 1)).expect("--run-dir DIR");
    let stage_args = StageArgs {
        run_dir: run_dir.into(),
        generation: backdrive_rt::child::FIRST_GENERATION,
        shadow: false,
        sets: Vec::new(),
        join_epoch_ns: None,
    };
    let ctx = RunContext::load_args(StageId::Estimator, &stage_args).unwrap_or_else(|e| panic!("{e}"));
    let ipc = Ipc::with_transport("estimator", &ctx.iceoryx2_toml, ctx.config.event_transport())
        .unwrap_or_else(|e| ctx.fail(&e.to_string()));
    let _sub: Sub<SensorRegisters> =
        ipc.subscriber(backdrive_types::topic::SENSOR, Qos::Control).unwrap_or_else(|e| ctx.fail(&e.to_string()));
    ctx.fail("opened a topic of another layout: the refusal did not happen");
}
