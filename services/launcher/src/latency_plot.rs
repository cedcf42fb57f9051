//! `backdrive plot latency RUN`: every stage's wake-up latency, response time and the
//! end-to-end latency of a run as percentile plots, in the manner of HdrHistogram's plotter:
//! x is the percentile on a log(1/(1−p)) axis (0 %, 90 %, 99 %, 99.9 %, …), y the latency in µs.
//!
//! Data: the run folder's `hgrm/<stage>.<figure>.hgrm` files (HdrHistogram percentile
//! distributions, µs), as the stages write them at their exit. cyclictest's distribution is
//! drawn on the wake-up axes when a cyclictest JSON file (`cyclictest -h N --json=FILE`) is
//! given, or found where `bench/jitter` leaves it: `cyclictest.json` in the run folder or in
//! one of its two parent folders (jitter's window folder holds `cyclictest.json` and
//! `run/<run folder>`).

use crate::plot::{render_png, Figure, Panel, PlotError, Series};
use std::path::{Path, PathBuf};

/// The figures drawn, one panel each: `.hgrm` stem, panel title.
const FIGURES: [(&str, &str); 3] = [
    ("wakeup_latency", "wake-up latency (release → running)"),
    ("response", "response time (release → output)"),
    ("end_to_end", "end-to-end latency (sensor read → actuator write)"),
];

/// Highest decade of the percentile axis: 99.9999 % (1/(1−p) = 10^6).
const MAX_DECADE: u32 = 6;

/// Why `backdrive plot latency` drew nothing.
#[derive(Debug)]
pub enum LatencyPlotError {
    /// RUN is not a folder.
    NoRun {
        path: PathBuf,
    },
    /// RUN has no `hgrm/*.hgrm` files of the figures drawn (not a run folder, or its stages
    /// did not finish).
    NoHistograms {
        path: PathBuf,
    },
    /// An `.hgrm` file could not be read or has a malformed row (1-based line).
    Hgrm {
        path: PathBuf,
        line: usize,
        why: String,
    },
    /// The cyclictest JSON file could not be read or understood.
    Cyclictest {
        path: PathBuf,
        why: String,
    },
    Plot(PlotError),
}

impl std::fmt::Display for LatencyPlotError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LatencyPlotError::NoRun { path } => write!(f, "{}: no such run folder", path.display()),
            LatencyPlotError::NoHistograms { path } => write!(
                f,
                "{}: no latency histograms (hgrm/*.wakeup_latency.hgrm, *.response.hgrm, *.end_to_end.hgrm): \
                 not the run folder of a finished `backdrive launch`",
                path.display()
            ),
            LatencyPlotError::Hgrm { path, line, why } => write!(f, "{}:{line}: {why}", path.display()),
            LatencyPlotError::Cyclictest { path, why } => write!(f, "{}: {why}", path.display()),
            LatencyPlotError::Plot(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for LatencyPlotError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            LatencyPlotError::Plot(e) => Some(e),
            _ => None,
        }
    }
}

/// One percentile distribution: (percentile p in [0, 1], value µs), p non-decreasing.
#[derive(Debug, Clone, PartialEq)]
pub struct Distribution {
    pub points: Vec<(f64, f64)>,
    /// Samples behind it.
    pub count: u64,
}

impl Distribution {
    /// The plotted curve: x = log10(1/(1−p)), y = µs. The last point (p = 1, the maximum) is
    /// drawn at the resolution of the sample count, 1 − 1/count.
    pub fn curve(&self) -> (Vec<f64>, Vec<f64>) {
        let x_max = (self.count.max(1) as f64).log10();
        self.points.iter().map(|&(p, v)| (percentile_x(p).min(x_max), v)).unzip()
    }
}

/// x position of percentile `p` on a log(1/(1−p)) axis: log10(1/(1−p)), +∞ for p = 1.
pub fn percentile_x(p: f64) -> f64 {
    if p >= 1.0 {
        f64::INFINITY
    } else {
        -(1.0 - p.max(0.0)).log10()
    }
}

/// The axis' ticks: 0 %, 90 %, 99 %, 99.9 %, … up to `decades`.
fn percentile_ticks(decades: u32) -> Vec<(f64, String)> {
    (0..=decades)
        .map(|d| {
            let label = match d {
                0 => "0%".to_string(),
                1 => "90%".to_string(),
                d => format!("99.{}%", "9".repeat(d as usize - 2)).replace("99.%", "99%"),
            };
            (d as f64, label)
        })
        .collect()
}

/// Parses HdrHistogram's percentile distribution text (`Value Percentile TotalCount
/// 1/(1-Percentile)` rows, `#[` footer lines), values in µs.
pub fn parse_hgrm(text: &str) -> Result<Distribution, (usize, String)> {
    let mut points = Vec::new();
    let mut count = 0u64;
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with("Value") {
            continue;
        }
        if let Some(rest) = l.strip_prefix("#[") {
            if let Some(tc) = rest.split("Total count").nth(1) {
                let n = tc.trim_start_matches(|c: char| c == ' ' || c == '=').trim_end_matches(']').trim();
                count = n.parse().map_err(|_| (i + 1, format!("bad total count {n:?}")))?;
            }
            continue;
        }
        let mut f = l.split_whitespace();
        let (Some(v), Some(p)) = (f.next(), f.next()) else {
            return Err((i + 1, format!("expected `value percentile count`, got {l:?}")));
        };
        let v: f64 = v.parse().map_err(|_| (i + 1, format!("bad value {v:?}")))?;
        let p: f64 = p.parse().map_err(|_| (i + 1, format!("bad percentile {p:?}")))?;
        if !(0.0..=1.0).contains(&p) || !v.is_finite() {
            return Err((i + 1, format!("percentile {p} or value {v} out of range")));
        }
        points.push((p, v));
    }
    Ok(Distribution { points, count })
}

/// cyclictest's latency distribution from its `--json` output (`thread.<n>.histogram`: µs bin
/// → count; `cycles`: all samples, those above the histogram's range included), all threads
/// merged. `None` if it holds no histogram (cyclictest without `-h`).
pub fn parse_cyclictest(text: &str) -> Result<Option<Distribution>, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let threads = v.get("thread").and_then(|t| t.as_object()).ok_or("no \"thread\" object")?;
    let mut bins: std::collections::BTreeMap<u64, u64> = Default::default();
    let (mut cycles, mut max_us) = (0u64, 0f64);
    for (k, t) in threads {
        cycles += t.get("cycles").and_then(|c| c.as_u64()).ok_or_else(|| format!("thread {k}: no cycles"))?;
        max_us = max_us.max(t.get("max").and_then(|m| m.as_f64()).unwrap_or(0.0));
        if let Some(h) = t.get("histogram").and_then(|h| h.as_object()) {
            for (bin, c) in h {
                let b: u64 = bin.parse().map_err(|_| format!("thread {k}: bad histogram bin {bin:?}"))?;
                *bins.entry(b).or_default() += c.as_u64().ok_or_else(|| format!("thread {k}: bad count of bin {b}"))?;
            }
        }
    }
    let in_range: u64 = bins.values().sum();
    if in_range == 0 || cycles == 0 {
        return Ok(None);
    }
    let total = cycles.max(in_range);
    let mut points = Vec::with_capacity(bins.len() + 1);
    let mut cum = 0u64;
    for (b, c) in bins {
        cum += c;
        points.push((cum as f64 / total as f64, b as f64));
    }
    if total > in_range {
        // Samples above the histogram's range: only the maximum is known.
        points.push((1.0, max_us));
    }
    Ok(Some(Distribution { points, count: total }))
}

/// cyclictest's JSON for `run`: `explicit`, else `cyclictest.json` in the run folder or one of
/// its two parents (bench/jitter's layout).
fn find_cyclictest(run: &Path, explicit: Option<&Path>) -> Option<PathBuf> {
    if let Some(p) = explicit {
        return Some(p.to_path_buf());
    }
    run.ancestors().take(3).map(|d| d.join("cyclictest.json")).find(|p| p.is_file())
}

/// The stages' distributions of one figure (`.hgrm` stem), in pipeline order.
fn stage_distributions(run: &Path, stem: &str) -> Result<Vec<(String, Distribution)>, LatencyPlotError> {
    use backdrive_types::StageId;
    let order =
        [StageId::Plant, StageId::SensorReader, StageId::Estimator, StageId::Controller, StageId::ActuatorWriter];
    let mut out = Vec::new();
    for id in order {
        let path = run.join("hgrm").join(format!("{}.{stem}.hgrm", id.name()));
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        let d = parse_hgrm(&text).map_err(|(line, why)| LatencyPlotError::Hgrm { path: path.clone(), line, why })?;
        if !d.points.is_empty() {
            out.push((id.name().to_string(), d));
        }
    }
    Ok(out)
}

/// What [`plot_latency`] drew.
#[derive(Debug, Clone, PartialEq)]
pub struct LatencyPlot {
    pub png: PathBuf,
    /// Series drawn per panel (stages, plus cyclictest on the wake-up panel).
    pub series: Vec<(String, Vec<String>)>,
    /// The cyclictest file drawn, if any.
    pub cyclictest: Option<PathBuf>,
}

/// Width and height of the figure (px).
pub const SIZE_PX: (u32, u32) = (1400, 1500);

/// Draws the latency figure of run folder `run` to `out` (default `RUN/latency.png`).
pub fn plot_latency(
    run: &Path,
    out: Option<&Path>,
    cyclictest: Option<&Path>,
) -> Result<LatencyPlot, LatencyPlotError> {
    if !run.is_dir() {
        return Err(LatencyPlotError::NoRun { path: run.to_path_buf() });
    }
    let ct_path = find_cyclictest(run, cyclictest);
    let ct = match &ct_path {
        Some(p) => {
            let text = backdrive_config::read_regular(p)
                .map_err(|e| LatencyPlotError::Cyclictest { path: p.clone(), why: e.to_string() })?;
            parse_cyclictest(&text).map_err(|why| LatencyPlotError::Cyclictest { path: p.clone(), why })?
        }
        None => None,
    };
    let mut panels = Vec::new();
    let mut drawn = Vec::new();
    let mut decades = 3u32;
    for (stem, title) in FIGURES {
        let mut dists = stage_distributions(run, stem)?;
        if stem == "wakeup_latency" {
            if let Some(d) = &ct {
                dists.push(("cyclictest".to_string(), d.clone()));
            }
        }
        if dists.is_empty() {
            continue;
        }
        let mut names = Vec::new();
        let series: Vec<Series> = dists
            .iter()
            .map(|(name, d)| {
                decades = decades.max((d.count.max(1) as f64).log10().ceil() as u32);
                names.push(name.clone());
                let (xs, ys) = d.curve();
                let label = format!("{name} (n = {})", d.count);
                if name == "cyclictest" {
                    Series::dashed(label, xs, ys)
                } else {
                    Series::line(label, xs, ys)
                }
            })
            .collect();
        drawn.push((stem.to_string(), names));
        panels.push(Panel::new(title, "percentile", "latency [µs]", series));
    }
    if panels.is_empty() {
        return Err(LatencyPlotError::NoHistograms { path: run.to_path_buf() });
    }
    let ticks = percentile_ticks(decades.min(MAX_DECADE));
    for p in &mut panels {
        p.x_ticks = ticks.clone();
    }
    let name = run.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let fig = Figure {
        title: format!("latency percentiles of run {name}"),
        grid: (panels.len(), 1),
        panels,
        size_px: SIZE_PX,
    };
    let png = out.map(Path::to_path_buf).unwrap_or_else(|| run.join("latency.png"));
    render_png(&fig, &png).map_err(LatencyPlotError::Plot)?;
    Ok(LatencyPlot { png, series: drawn, cyclictest: ct.is_some().then_some(ct_path).flatten() })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HGRM: &str = "       Value     Percentile TotalCount 1/(1-Percentile)\n\n\
        \x20     12.000 0.000000000000          1           1.00\n\
        \x20     20.000 0.500000000000        500           2.00\n\
        \x20     40.000 0.990000000000        490         100.00\n\
        \x20     90.000 1.000000000000         10\n\
        #[Mean    =       20.000, StdDeviation   =        5.000]\n\
        #[Max     =       90.000, Total count    =         1000]\n\
        #[Buckets =           10, SubBuckets     =         2048]\n";

    /// Rows become (p, µs) points, the footer gives the count; the maximum is drawn at the
    /// count's resolution (1000 samples: x = 3, the 99.9 % position).
    #[test]
    fn an_hgrm_file_becomes_a_percentile_curve() {
        let d = parse_hgrm(HGRM).unwrap();
        assert_eq!(d.count, 1000);
        assert_eq!(d.points, vec![(0.0, 12.0), (0.5, 20.0), (0.99, 40.0), (1.0, 90.0)]);
        let (xs, ys) = d.curve();
        assert_eq!(ys, vec![12.0, 20.0, 40.0, 90.0]);
        assert!((xs[1] - 2f64.log10()).abs() < 1e-12 && (xs[2] - 2.0).abs() < 1e-12, "{xs:?}");
        assert_eq!(xs[3], 3.0);
    }

    /// A malformed row names its line.
    #[test]
    fn a_bad_hgrm_row_names_its_line() {
        let bad = HGRM.replace("40.000 0.99", "40.000 nine");
        let (line, why) = parse_hgrm(&bad).unwrap_err();
        assert_eq!(line, 5, "{why}");
        assert!(why.contains("percentile"), "{why}");
    }

    /// cyclictest's bins become a cumulative distribution; samples beyond the histogram
    /// (cycles − binned) end it at the reported maximum.
    #[test]
    fn cyclictest_json_becomes_a_percentile_curve() {
        let j = r#"{"thread": {"0": {"histogram": {"3": 50, "5": 40, "9": 8}, "cycles": 100, "min": 3, "avg": 4.5, "max": 250}}}"#;
        let d = parse_cyclictest(j).unwrap().unwrap();
        assert_eq!(d.count, 100);
        assert_eq!(d.points, vec![(0.5, 3.0), (0.9, 5.0), (0.98, 9.0), (1.0, 250.0)]);
        assert_eq!(parse_cyclictest(r#"{"thread": {"0": {"cycles": 10}}}"#).unwrap(), None, "no -h histogram");
        assert!(parse_cyclictest("{}").is_err());
    }

    #[test]
    fn the_axis_is_labelled_in_percent() {
        let t: Vec<String> = percentile_ticks(4).into_iter().map(|t| t.1).collect();
        assert_eq!(t, ["0%", "90%", "99%", "99.9%", "99.99%"]);
        assert!((percentile_x(0.999) - 3.0).abs() < 1e-9);
    }
}
