//! The run's configuration: `launch.toml` with the command line's overrides, validated, and
//! the controller's gains checked against the sampled-data loop.

use backdrive_config::{ClockMode, ConfigError, LaunchConfig, Violation};
use std::path::PathBuf;

pub struct LaunchArgs {
    pub config: PathBuf,
    pub duration_s: Option<f64>,
    pub out: Option<PathBuf>,
    pub sim: bool,
    /// `--in-process`: the simulated clock's in-process runner (`pipeline.runner`).
    pub in_process: bool,
    /// `--no-mcap`: no `run.mcap` (`pipeline.mcap = false`).
    pub no_mcap: bool,
    /// Draw `latency.png` (`backdrive plot latency`) into the run folder at the end.
    pub plot: bool,
}

/// Why a launch's configuration is refused ([`effective_config`]).
#[derive(Debug)]
pub enum EffectiveConfigError {
    /// In the file: parsing, validation, the controller's stability or the swap schedule
    /// (file, line, key, message).
    Config(ConfigError),
    /// A command-line override out of range (`--duration` for `pipeline.duration_s`).
    CommandLine(Violation),
}

impl std::fmt::Display for EffectiveConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EffectiveConfigError::Config(e) => write!(f, "{e}"),
            EffectiveConfigError::CommandLine(v) => write!(f, "command line: {}: {}", v.key, v.message),
        }
    }
}

impl std::error::Error for EffectiveConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            EffectiveConfigError::Config(e) => Some(e),
            EffectiveConfigError::CommandLine(_) => None,
        }
    }
}

impl From<ConfigError> for EffectiveConfigError {
    fn from(e: ConfigError) -> Self {
        EffectiveConfigError::Config(e)
    }
}

/// Loads and validates the config with the command-line overrides.
pub fn effective_config(args: &LaunchArgs) -> Result<LaunchConfig, EffectiveConfigError> {
    let mut cfg = LaunchConfig::load(&args.config)?;
    if args.sim {
        cfg.pipeline.clock = ClockMode::Sim;
    }
    if args.in_process {
        cfg.pipeline.runner = backdrive_config::Runner::InProcess;
    }
    if args.no_mcap {
        cfg.pipeline.mcap = false;
    }
    if let Some(d) = args.duration_s {
        cfg.pipeline.duration_s = d;
    }
    if let Some(v) = cfg.validate().into_iter().next() {
        return Err(EffectiveConfigError::CommandLine(Violation {
            key: v.key.replace("pipeline.duration_s", "--duration"),
            message: v.message,
        }));
    }
    check_controller(&cfg, &args.config.display().to_string())?;
    if let Some(t) = cfg.swap.swap_at_s.iter().find(|t| **t >= cfg.pipeline.duration_s) {
        let key = "swap.swap_at_s";
        let line =
            backdrive_config::read_regular(&args.config).ok().and_then(|t| backdrive_config::line_of_key(&t, key));
        return Err(EffectiveConfigError::Config(ConfigError {
            file: args.config.display().to_string(),
            line,
            key: key.into(),
            message: format!("a swap at {t} s is after the end of the run ({} s)", cfg.pipeline.duration_s),
        }));
    }
    // The EtherCAT back-end runs in the hardware process (`backdrive stage plant`) or the
    // in-process runner: on the simulated clock against the drive emulator, in real time on
    // `hardware.ethercat.interface` (validation requires it there).
    Ok(cfg)
}

/// The controller's gains against the sampled-data loop of the configured plant (an unstable
/// inertia ratio or K_t is a configuration error, with the stable bound in the message):
/// `file` (a path or a label), the key's line in it if it is a file that has the key.
pub fn check_controller(cfg: &LaunchConfig, file: &str) -> Result<(), ConfigError> {
    if cfg.plant.model == backdrive_config::PlantModel::JointB {
        return Ok(()); // the 2-DOF servo's gains come from eq. (15)
    }
    controller::params_from_config(cfg).map(|_| ()).map_err(|e| ConfigError {
        file: file.into(),
        line: backdrive_config::read_regular(file).ok().and_then(|t| backdrive_config::line_of_key(&t, e.key)),
        key: e.key.into(),
        message: e.message.to_string(),
    })
}
