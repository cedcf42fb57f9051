//! The launcher's command-level error: every command's failure, printed once and mapped to its
//! exit code ([`crate::exit`]) in `main.rs`. A pipeline run reports itself (host check,
//! progress, report table, `pipeline stopped: …`) and hands back its verdict's code; what is
//! here is why a command failed around it.

use crate::calibrate::CalibrateError;
use crate::config_check::EffectiveConfigError;
use crate::control::SwapError;
use crate::identify::IdentifyError;
use crate::latency_plot::LatencyPlotError;
use crate::monitor::MonitorError;
use crate::scenario::ScenarioError;
use backdrive_config::ConfigError;

/// Why a `backdrive` command failed.
#[derive(Debug)]
pub enum LaunchError {
    /// `--config` (with the command line's overrides) is invalid.
    Config(EffectiveConfigError),
    Scenario(ScenarioError),
    Calibrate(CalibrateError),
    Identify(IdentifyError),
    Swap(SwapError),
    /// `backdrive replay` could not run (bad arguments or recording).
    Replay(crate::replay::ReplayError),
    /// `backdrive swap --preflight RUN`: the replay of RUN through the candidate left the
    /// tolerance; the swap was not requested.
    PreflightRefused {
        run: std::path::PathBuf,
        max_abs_command: f64,
        tolerance: f64,
    },
    /// `backdrive plot latency RUN` (or `launch --plot`) drew nothing.
    Plot(LatencyPlotError),
    Monitor(MonitorError),
    /// `backdrive stage <name>` with a name that is no stage.
    UnknownStage {
        name: String,
    },
}

impl LaunchError {
    /// The process exit code for this failure (README "Exit codes").
    pub fn exit_code(&self) -> i32 {
        match self {
            LaunchError::Config(_) | LaunchError::UnknownStage { .. } => crate::exit::BAD_CONFIG,
            LaunchError::Scenario(e) => e.exit_code(),
            LaunchError::Calibrate(e) => e.exit_code(),
            LaunchError::Identify(e) => e.exit_code(),
            LaunchError::Swap(e) => e.exit_code(),
            LaunchError::Replay(_) => crate::exit::BAD_CONFIG,
            LaunchError::PreflightRefused { .. } => crate::exit::PIPELINE_FAILED,
            LaunchError::Plot(LatencyPlotError::Plot(_)) => crate::exit::PIPELINE_FAILED,
            LaunchError::Plot(_) => crate::exit::BAD_CONFIG,
            LaunchError::Monitor(e) => e.exit_code(),
        }
    }
}

impl std::fmt::Display for LaunchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LaunchError::Config(e) => write!(f, "backdrive: invalid configuration: {e}"),
            LaunchError::Scenario(e) => write!(f, "backdrive: {e}"),
            LaunchError::Calibrate(e) => write!(f, "backdrive: {e}"),
            LaunchError::Identify(e) => write!(f, "backdrive: {e}"),
            LaunchError::Swap(e) => write!(f, "backdrive swap: {e}"),
            LaunchError::Replay(e) => write!(f, "backdrive replay: {e}"),
            LaunchError::PreflightRefused { run, max_abs_command, tolerance } => write!(
                f,
                "backdrive swap: refused by the preflight: the replay of {} through the candidate \
                 differs by {max_abs_command} in the command (tolerance {tolerance})",
                run.display()
            ),
            LaunchError::Plot(e) => write!(f, "backdrive plot latency: {e}"),
            LaunchError::Monitor(e) => write!(f, "backdrive monitor: {e}"),
            LaunchError::UnknownStage { name } => write!(f, "backdrive: unknown stage {name}"),
        }
    }
}

impl std::error::Error for LaunchError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LaunchError::Config(e) => Some(e),
            LaunchError::Scenario(e) => Some(e),
            LaunchError::Calibrate(e) => Some(e),
            LaunchError::Identify(e) => Some(e),
            LaunchError::Swap(e) => Some(e),
            LaunchError::Replay(e) => Some(e),
            LaunchError::PreflightRefused { .. } | LaunchError::UnknownStage { .. } => None,
            LaunchError::Plot(e) => Some(e),
            LaunchError::Monitor(e) => Some(e),
        }
    }
}

impl From<ConfigError> for LaunchError {
    fn from(e: ConfigError) -> Self {
        LaunchError::Config(EffectiveConfigError::Config(e))
    }
}

/// `From<E> for LaunchError` for each error `E` that is a variant's payload as it is.
macro_rules! launch_error_from {
    ($($error:ty => $variant:ident),* $(,)?) => {$(
        impl From<$error> for LaunchError {
            fn from(e: $error) -> Self {
                LaunchError::$variant(e)
            }
        }
    )*};
}

launch_error_from!(
    EffectiveConfigError => Config,
    ScenarioError => Scenario,
    CalibrateError => Calibrate,
    IdentifyError => Identify,
    SwapError => Swap,
    LatencyPlotError => Plot,
    MonitorError => Monitor,
);
