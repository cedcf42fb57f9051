//! The hardware process of the pipeline with the back-end `[hardware] backend` names: the
//! loopback plant, or [`EthercatBackend`] (on the simulated clock the drive emulator with the
//! same joint-A physics). Both run in `plant::process::run_backend`, the same loop (its clock,
//! command supervision, amplifier watchdog and truth rows). `backdrive stage plant` runs this.

use crate::EthercatBackend;
use backdrive_config::Backend;
use backdrive_rt::child::RunContext;

/// Runs the hardware process of `ctx.config` (never returns).
pub fn run(ctx: RunContext) -> std::convert::Infallible {
    match ctx.config.hardware.backend {
        Backend::Loopback => plant::process::run(ctx),
        Backend::Ethercat => {
            let b = EthercatBackend::from_config(&ctx.config).unwrap_or_else(|e| ctx.fail(&e.to_string()));
            plant::process::run_backend(ctx, b)
        }
    }
}
