//! The run's configuration: `launch.toml` with the command line's overrides, validated, and
//! the controller's gains checked against the sampled-data loop.

use backdrive_rt::config::{ClockMode, LaunchConfig};
use std::path::PathBuf;

pub struct LaunchArgs {
    pub config: PathBuf,
    pub duration_s: Option<f64>,
    pub out: Option<PathBuf>,
    pub sim: bool,
}

/// Loads and validates the config with the command-line overrides.
pub fn effective_config(args: &LaunchArgs) -> Result<LaunchConfig, String> {
    let mut cfg = LaunchConfig::load(&args.config).map_err(|e| e.to_string())?;
    if args.sim {
        cfg.pipeline.clock = ClockMode::Sim;
    }
    if let Some(d) = args.duration_s {
        cfg.pipeline.duration_s = d;
    }
    if let Some(v) = cfg.validate().into_iter().next() {
        return Err(format!("command line: {}: {}", v.key.replace("pipeline.duration_s", "--duration"), v.message));
    }
    check_controller(&cfg, &args.config.display().to_string())?;
    if let Some(t) = cfg.swap.swap_at_s.iter().find(|t| **t >= cfg.pipeline.duration_s) {
        let file = args.config.display().to_string();
        let line = std::fs::read_to_string(&args.config)
            .ok()
            .and_then(|t| backdrive_rt::config::line_of_key(&t, "swap.swap_at_s"))
            .map(|l| format!(":{l}"))
            .unwrap_or_default();
        return Err(format!(
            "{file}{line}: key `swap.swap_at_s`: a swap at {t} s is after the end of the run ({} s)",
            cfg.pipeline.duration_s
        ));
    }
    Ok(cfg)
}

/// The controller's gains against the sampled-data loop of the configured plant (an unstable
/// inertia ratio or K_t is a configuration error, with the stable bound in the message).
pub fn check_controller(cfg: &LaunchConfig, file: &str) -> Result<(), String> {
    if cfg.plant.model == backdrive_rt::config::PlantModel::JointB {
        return Ok(()); // the 2-DOF servo's gains come from eq. (15)
    }
    controller::params_from_config(cfg).map(|_| ()).map_err(|e| {
        let line = std::fs::read_to_string(file).ok().and_then(|t| backdrive_rt::config::line_of_key(&t, e.key));
        match line {
            Some(l) => format!("{file}:{l}: key `{}`: {}", e.key, e.message),
            None => format!("{file}: key `{}`: {}", e.key, e.message),
        }
    })
}
