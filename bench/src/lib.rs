//! backdrive-bench: the pure parts of the benchmarks (no processes, no clocks, no I/O).
//!
//! The `jitter` binary compares a pipeline stage's wake-up latency with cyclictest running in
//! the same window (rt-measurement.md §4.6). Both sides are brought to one representation,
//! 1 µs floor bins, and every percentile uses ONE definition: the smallest `v` whose
//! cumulative count is `≥ ⌈p·n⌉` (at least 1), overflow counted above the range.
//!
//! * [`UsHist`]: a histogram in 1 µs floor bins plus an overflow count (cyclictest's layout);
//!   [`parse_cyclictest_json`] / [`parse_cyclictest_histfile`] read cyclictest's output into it.
//! * [`Hgrm`]: the pipeline's `.hgrm` percentile-distribution text. It is a *sparse* CDF (one
//!   row per quantile tick, 5 ticks per half-distance), exact at its rows only, so a percentile
//!   taken from it is a bracket `[lo, hi]` in floor-µs ([`Hgrm::bracket_us`]).
//! * [`resolve_app_quantile`]: picks the pipeline value: the full-resolution HDR summary value
//!   from `report.json` (same rank definition, computed by `hdrhistogram`) when it lies inside
//!   the hgrm bracket, else the bracket's upper end.
//! * [`ratio`], [`excess`], [`median`], [`range`]: the comparison maths.
//! * [`set_trigger`], [`toml_get_int`]: the config-variant text edits.
//! * [`plan_windows`]: which trigger and which CPU each window gets.
//! * [`PipelineReport::from_json`]: the fields of `report.json` the benchmark uses.

pub mod chain;

use backdrive_report::Report;
use std::path::{Path, PathBuf};

/// The workspace root (the parent of `bench/`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."))
}

/// No `backdrive` binary next to the benchmark nor in `target/release` ([`find_backdrive`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackdriveNotFound {
    /// Where it was looked for.
    pub searched: Vec<PathBuf>,
}

impl std::fmt::Display for BackdriveNotFound {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "backdrive binary not found: `cargo build --release -p launcher` or pass --backdrive")
    }
}

impl std::error::Error for BackdriveNotFound {}

/// The `backdrive` binary a benchmark runs: `explicit` (`--backdrive`), else the one next to the
/// benchmark's own binary, else `target/release/backdrive`.
pub fn find_backdrive(explicit: Option<&Path>) -> Result<PathBuf, BackdriveNotFound> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    let mut cands = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        if let Some(d) = exe.parent() {
            cands.push(d.join("backdrive"));
        }
    }
    cands.push(workspace_root().join("target/release/backdrive"));
    match cands.iter().find(|p| p.exists()) {
        Some(p) => Ok(p.clone()),
        None => Err(BackdriveNotFound { searched: cands }),
    }
}

use serde::Serialize;

/// The percentiles reported, as (label, parts per million). `max` is p = 1.
pub const PERCENTILES: [(&str, u32); 6] =
    [("p50", 500_000), ("p90", 900_000), ("p99", 990_000), ("p99.9", 999_000), ("p99.99", 999_900), ("max", 1_000_000)];

/// Rank (1-based) of the `ppm`/1e6 quantile among `n` samples: `max(1, ⌈ppm·n/1e6⌉)`,
/// computed in integers (no float rounding at exact products). 0 for `n == 0`.
pub fn rank(ppm: u32, n: u64) -> u64 {
    if n == 0 {
        return 0;
    }
    let num = ppm as u128 * n as u128;
    let r = num.div_ceil(1_000_000) as u64;
    r.clamp(1, n)
}

/// A percentile read from a histogram with a bounded range.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", content = "us", rename_all = "snake_case")]
pub enum Quantile {
    /// The value in µs (floor).
    Exact(u64),
    /// The rank fell into the overflow: the value is at least this many µs.
    AtLeast(u64),
}

impl Quantile {
    /// The value if it is exact.
    pub fn exact(self) -> Option<u64> {
        match self {
            Quantile::Exact(v) => Some(v),
            Quantile::AtLeast(_) => None,
        }
    }
    /// The value, or the lower bound.
    pub fn value(self) -> u64 {
        match self {
            Quantile::Exact(v) | Quantile::AtLeast(v) => v,
        }
    }
}

impl std::fmt::Display for Quantile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Quantile::Exact(v) => write!(f, "{v}"),
            Quantile::AtLeast(v) => write!(f, ">={v}"),
        }
    }
}

/// Latencies in 1 µs floor bins: `bins[i]` = samples with `⌊L/1 µs⌋ == i`, and `overflow` =
/// samples `≥ bins.len()` µs. `max_us` is the exact maximum if known (cyclictest reports it).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct UsHist {
    pub bins: Vec<u64>,
    pub overflow: u64,
    pub min_us: Option<u64>,
    pub max_us: Option<u64>,
}

impl UsHist {
    /// A histogram with `n_bins` empty bins.
    pub fn with_bins(n_bins: usize) -> Self {
        UsHist { bins: vec![0; n_bins], ..Default::default() }
    }

    /// Records one value (µs); for tests and synthetic data.
    pub fn record(&mut self, us: u64) {
        match self.bins.get_mut(us as usize) {
            Some(b) => *b += 1,
            None => self.overflow += 1,
        }
        self.min_us = Some(self.min_us.map_or(us, |m| m.min(us)));
        self.max_us = Some(self.max_us.map_or(us, |m| m.max(us)));
    }

    /// All samples, overflow included.
    pub fn total(&self) -> u64 {
        self.bins.iter().sum::<u64>() + self.overflow
    }

    /// The percentile by the one definition (overflow counted above the range). `max` (ppm
    /// 1e6) and any rank inside the overflow that is the last sample use `max_us` if known.
    /// `None` for an empty histogram.
    pub fn percentile(&self, ppm: u32) -> Option<Quantile> {
        let n = self.total();
        if n == 0 {
            return None;
        }
        let r = rank(ppm, n);
        let mut cum = 0u64;
        for (v, c) in self.bins.iter().enumerate() {
            cum += c;
            if cum >= r {
                return Some(Quantile::Exact(v as u64));
            }
        }
        // In the overflow.
        match self.max_us {
            Some(m) if r == n => Some(Quantile::Exact(m)),
            _ => Some(Quantile::AtLeast(self.bins.len() as u64)),
        }
    }

    /// Samples `≥ us` µs. `None` if `us` lies beyond the range and the overflow is not empty
    /// (the overflow samples cannot be split), unless `max_us` shows none can reach `us`.
    pub fn count_at_least(&self, us: u64) -> Option<u64> {
        let len = self.bins.len() as u64;
        if us <= len {
            let in_range: u64 = self.bins.iter().skip(us as usize).sum();
            return Some(in_range + self.overflow);
        }
        if self.overflow == 0 || self.max_us.is_some_and(|m| m < us) {
            Some(0)
        } else {
            None
        }
    }
}

/// One measurement thread of a cyclictest run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CtThread {
    pub thread: u32,
    pub cpu: Option<i64>,
    /// Wake-ups measured (cyclictest's `cycles`, overflow included).
    pub cycles: u64,
    pub min_us: u64,
    pub avg_us: f64,
    pub max_us: u64,
    pub hist: UsHist,
}

/// Why cyclictest's `--json` output was not understood ([`parse_cyclictest_json`]).
#[derive(Debug)]
pub enum CyclictestJsonError {
    Json(serde_json::Error),
    NoThreads,
    /// A `thread` key that is not a number.
    ThreadKey {
        key: String,
    },
    NoCycles {
        thread: String,
    },
    /// A `histogram` key that is not a bin number.
    BinKey {
        bin: String,
    },
    /// A bin's count that is not a number.
    BinCount {
        bin: String,
    },
    /// A bin at or beyond the run's `-h`.
    BinOutside {
        bin: usize,
        n_bins: usize,
    },
    /// More samples in the bins than cycles.
    Overbinned {
        thread: String,
        in_range: u64,
        cycles: u64,
    },
}

impl std::fmt::Display for CyclictestJsonError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use CyclictestJsonError as E;
        write!(f, "cyclictest json: ")?;
        match self {
            E::Json(e) => write!(f, "{e}"),
            E::NoThreads => write!(f, "no \"thread\" object"),
            E::ThreadKey { key } => write!(f, "thread key {key:?}"),
            E::NoCycles { thread } => write!(f, "thread {thread}: no cycles"),
            E::BinKey { bin } => write!(f, "bin {bin:?}"),
            E::BinCount { bin } => write!(f, "bin {bin} count"),
            E::BinOutside { bin, n_bins } => write!(f, "bin {bin} outside -h {n_bins}"),
            E::Overbinned { thread, in_range, cycles } => {
                write!(f, "thread {thread}: {in_range} binned > {cycles} cycles")
            }
        }
    }
}

impl std::error::Error for CyclictestJsonError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CyclictestJsonError::Json(e) => Some(e),
            _ => None,
        }
    }
}

/// Parses cyclictest's `--json=FILE` output (rt-tests 2.x). Its `histogram` object lists the
/// non-empty in-range bins only; `n_bins` is the `-h` value the run used. The overflow is
/// `cycles − Σ bins`.
pub fn parse_cyclictest_json(text: &str, n_bins: usize) -> Result<Vec<CtThread>, CyclictestJsonError> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(CyclictestJsonError::Json)?;
    let threads = v.get("thread").and_then(|t| t.as_object()).ok_or(CyclictestJsonError::NoThreads)?;
    let mut out = Vec::new();
    for (k, t) in threads {
        let thread: u32 = k.parse().map_err(|_| CyclictestJsonError::ThreadKey { key: k.clone() })?;
        let num = |name: &str| t.get(name).and_then(|x| x.as_f64());
        let cycles = t
            .get("cycles")
            .and_then(|x| x.as_u64())
            .ok_or_else(|| CyclictestJsonError::NoCycles { thread: k.clone() })?;
        let mut hist = UsHist::with_bins(n_bins);
        if let Some(h) = t.get("histogram").and_then(|h| h.as_object()) {
            for (bin, c) in h {
                let b: usize = bin.parse().map_err(|_| CyclictestJsonError::BinKey { bin: bin.clone() })?;
                let c = c.as_u64().ok_or_else(|| CyclictestJsonError::BinCount { bin: bin.clone() })?;
                if b >= n_bins {
                    return Err(CyclictestJsonError::BinOutside { bin: b, n_bins });
                }
                hist.bins[b] += c;
            }
        }
        let in_range: u64 = hist.bins.iter().sum();
        if in_range > cycles {
            return Err(CyclictestJsonError::Overbinned { thread: k.clone(), in_range, cycles });
        }
        hist.overflow = cycles - in_range;
        let min_us = num("min").unwrap_or(0.0) as u64;
        let max_us = num("max").unwrap_or(0.0) as u64;
        if cycles > 0 {
            hist.min_us = Some(min_us);
            hist.max_us = Some(max_us);
        }
        out.push(CtThread {
            thread,
            cpu: t.get("cpu").and_then(|x| x.as_i64()),
            cycles,
            min_us,
            avg_us: num("avg").unwrap_or(0.0),
            max_us,
            hist,
        });
    }
    out.sort_by_key(|t| t.thread);
    Ok(out)
}

/// Why cyclictest's `-h` histogram text was not understood ([`parse_cyclictest_histfile`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HistfileError {
    BadRow {
        line: String,
    },
    NoRows,
    NoThreadColumns,
    /// A row with another number of columns than the first.
    RowWidth {
        bin: usize,
        columns: usize,
        expected: usize,
    },
}

impl std::fmt::Display for HistfileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "cyclictest histogram: ")?;
        match self {
            HistfileError::BadRow { line } => write!(f, "bad row {line:?}"),
            HistfileError::NoRows => write!(f, "no rows"),
            HistfileError::NoThreadColumns => write!(f, "no thread columns"),
            HistfileError::RowWidth { bin, columns, expected } => {
                write!(f, "row {bin} has {columns} columns, expected {expected}")
            }
        }
    }
}

impl std::error::Error for HistfileError {}

/// Parses cyclictest's `-h` histogram text (stdout or `--histfile`): `NNNNNN c0 [c1 …]` rows
/// and the `# Min/Max Latencies`, `# Histogram Overflows` footers. One [`UsHist`] per thread
/// column. `-H` (histofall) adds a summary column, which is not a thread: pass
/// `summary_column = true` to drop it.
pub fn parse_cyclictest_histfile(text: &str, summary_column: bool) -> Result<Vec<UsHist>, HistfileError> {
    let mut rows: Vec<(usize, Vec<u64>)> = Vec::new();
    let footer = |line: &str, key: &str| -> Option<Vec<u64>> {
        let rest = line.strip_prefix(key)?;
        Some(rest.split_whitespace().filter_map(|s| s.parse().ok()).collect())
    };
    let (mut mins, mut maxs, mut ovf) = (None, None, None);
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with('#') {
            if let Some(v) = footer(line, "# Min Latencies:") {
                mins = Some(v);
            } else if let Some(v) = footer(line, "# Max Latencies:") {
                maxs = Some(v);
            } else if let Some(v) = footer(line, "# Histogram Overflows:") {
                ovf = Some(v);
            }
            continue;
        }
        let mut it = line.split_whitespace();
        let Some(bin) = it.next().and_then(|s| s.parse::<usize>().ok()) else {
            continue;
        };
        let counts: Result<Vec<u64>, _> = it.map(|s| s.parse::<u64>()).collect();
        let counts = counts.map_err(|_| HistfileError::BadRow { line: line.to_string() })?;
        rows.push((bin, counts));
    }
    let Some(width) = rows.first().map(|r| r.1.len()) else {
        return Err(HistfileError::NoRows);
    };
    let threads = if summary_column { width.saturating_sub(1) } else { width };
    if threads == 0 {
        return Err(HistfileError::NoThreadColumns);
    }
    let n_bins = rows.iter().map(|r| r.0 + 1).max().unwrap_or(0);
    let mut out = vec![UsHist::with_bins(n_bins); threads];
    for (bin, counts) in &rows {
        if counts.len() != width {
            return Err(HistfileError::RowWidth { bin: *bin, columns: counts.len(), expected: width });
        }
        for (t, h) in out.iter_mut().enumerate() {
            h.bins[*bin] += counts[t];
        }
    }
    for (t, h) in out.iter_mut().enumerate() {
        h.overflow = ovf.as_ref().and_then(|v| v.get(t).copied()).unwrap_or(0);
        h.min_us = mins.as_ref().and_then(|v| v.get(t).copied());
        h.max_us = maxs.as_ref().and_then(|v| v.get(t).copied());
    }
    Ok(out)
}

/// One row of an `.hgrm` file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HgrmRow {
    /// `value_iterated_to`: the highest equivalent value of the HDR bucket, ns.
    pub value_ns: u64,
    /// The quantile tick of this row.
    pub quantile: f64,
    /// Samples since the previous row (the file's "TotalCount" column holds this).
    pub step: u64,
    /// Samples `≤ value_ns` (exact).
    pub cum: u64,
}

/// A parsed `.hgrm` percentile distribution: an exact CDF at its rows, nothing in between.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Hgrm {
    pub rows: Vec<HgrmRow>,
    /// `Total count` from the footer (if present).
    pub total_count: Option<u64>,
    /// `Max` from the footer, ns (if present).
    pub max_ns: Option<u64>,
}

fn us_text_to_ns(s: &str) -> Option<u64> {
    let v: f64 = s.trim_end_matches(',').parse().ok()?;
    if !v.is_finite() || v < 0.0 {
        return None;
    }
    Some((v * 1000.0).round() as u64)
}

/// Why an `.hgrm` text was not understood ([`parse_hgrm`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HgrmError {
    /// A running-total third column that goes down.
    TotalDecreases {
        line: String,
    },
    ValuesDecrease {
        line: String,
    },
    /// A footer with samples but no rows.
    NoRows,
    /// The rows' counts do not add up to the footer's total.
    CountMismatch {
        rows_sum: u64,
        footer: u64,
    },
}

impl std::fmt::Display for HgrmError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HgrmError::TotalDecreases { line } => write!(f, "hgrm: running total decreases at {line:?}"),
            HgrmError::ValuesDecrease { line } => write!(f, "hgrm: values decrease at {line:?}"),
            HgrmError::NoRows => write!(f, "hgrm: no rows"),
            HgrmError::CountMismatch { rows_sum, footer } => {
                write!(f, "hgrm: rows sum to {rows_sum}, footer says {footer}")
            }
        }
    }
}

impl std::error::Error for HgrmError {}

/// Parses the pipeline's `.hgrm` text (values in µs with 3 decimals, i.e. exact ns). The
/// third column is taken as the count since the previous row (what the pipeline writes);
/// set `cumulative_column` for files whose third column is a running total (Java style).
pub fn parse_hgrm(text: &str, cumulative_column: bool) -> Result<Hgrm, HgrmError> {
    let mut rows = Vec::new();
    let mut cum = 0u64;
    let (mut total_count, mut max_ns) = (None, None);
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with('#') {
            // #[Max     =     2344.959, Total count    =         4950]
            let body = line.trim_start_matches('#').trim_matches(|c| c == '[' || c == ']');
            for part in body.split(',') {
                let mut kv = part.splitn(2, '=');
                let (k, v) = (kv.next().unwrap_or("").trim(), kv.next().unwrap_or("").trim());
                match k {
                    "Max" => max_ns = us_text_to_ns(v),
                    "Total count" => total_count = v.parse().ok(),
                    _ => {}
                }
            }
            continue;
        }
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() < 3 {
            continue;
        }
        let (Some(value_ns), Ok(quantile), Ok(count)) =
            (us_text_to_ns(toks[0]), toks[1].parse::<f64>(), toks[2].parse::<u64>())
        else {
            continue; // the header line
        };
        let step = if cumulative_column {
            count.checked_sub(cum).ok_or_else(|| HgrmError::TotalDecreases { line: line.to_string() })?
        } else {
            count
        };
        if let Some(prev) = rows.last().map(|r: &HgrmRow| r.value_ns) {
            if value_ns < prev {
                return Err(HgrmError::ValuesDecrease { line: line.to_string() });
            }
        }
        cum += step;
        rows.push(HgrmRow { value_ns, quantile, step, cum });
    }
    if rows.is_empty() && total_count.unwrap_or(0) > 0 {
        return Err(HgrmError::NoRows);
    }
    if let Some(t) = total_count {
        if t != cum {
            return Err(HgrmError::CountMismatch { rows_sum: cum, footer: t });
        }
    }
    Ok(Hgrm { rows, total_count, max_ns })
}

impl Hgrm {
    /// Samples.
    pub fn total(&self) -> u64 {
        self.rows.last().map_or(0, |r| r.cum)
    }

    /// The one-definition percentile, bracketed in floor µs: the sample of rank ⌈p·n⌉ lies in
    /// `(value[i−1], value[i]]` for the first row `i` with `cum ≥ rank`, so its floor-µs value
    /// lies in `[⌊value[i−1]⌋, ⌊value[i]⌋]` (`lo = hi` when exact, e.g. at ticks p50, p90 and
    /// at max). `None` for an empty file.
    pub fn bracket_us(&self, ppm: u32) -> Option<(u64, u64)> {
        let r = rank(ppm, self.total());
        if r == 0 {
            return None;
        }
        let i = self.rows.iter().position(|row| row.cum >= r)?;
        let hi = self.rows[i].value_ns / 1000;
        // Exact: the quantile is one of the file's ticks (its row is the first bucket reaching
        // it), or the max, or the rank lies in the first row (the minimum's bucket).
        let is_tick = self.rows.iter().any(|row| (row.quantile * 1e6).round() as u32 == ppm);
        if is_tick || ppm == 1_000_000 || i == 0 {
            return Some((hi, hi));
        }
        let lo = self.rows[..i].iter().rev().find(|row| row.cum < r).map_or(0, |row| row.value_ns / 1000);
        Some((lo, hi))
    }
}

/// Where a pipeline percentile came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AppSource {
    /// `report.json`'s HDR summary (`value_at_quantile`, same rank definition, full HDR
    /// resolution), floored to µs, inside the hgrm bracket.
    HdrSummary,
    /// The hgrm bracket's upper end (no summary value, or the summary fell outside).
    HgrmUpper,
}

/// The pipeline's value for one percentile: the HDR summary value (ns, floored to µs) if it
/// lies inside the hgrm bracket, otherwise the bracket's upper end.
pub fn resolve_app_quantile(summary_ns: Option<u64>, bracket_us: (u64, u64)) -> (u64, AppSource) {
    let (lo, hi) = bracket_us;
    match summary_ns.map(|ns| ns / 1000) {
        Some(v) if v >= lo && v <= hi => (v, AppSource::HdrSummary),
        _ => (hi, AppSource::HgrmUpper),
    }
}

/// `app / ct`; `None` when cyclictest's value is 0 (no ratio).
pub fn ratio(app: u64, ct: u64) -> Option<f64> {
    if ct == 0 {
        None
    } else {
        Some(app as f64 / ct as f64)
    }
}

/// `app − ct` (µs, signed).
pub fn excess(app: u64, ct: u64) -> i64 {
    app as i64 - ct as i64
}

/// The median (mean of the two middle values for an even count); NaNs are ignored.
pub fn median(xs: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = xs.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 { v[m] } else { (v[m - 1] + v[m]) / 2.0 })
}

/// `(min, max)`; NaNs are ignored.
pub fn range(xs: &[f64]) -> Option<(f64, f64)> {
    let mut it = xs.iter().copied().filter(|x| !x.is_nan());
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), x| (lo.min(x), hi.max(x))))
}

/// Releases cyclictest should have had: `⌊duration / interval⌋`.
pub fn ct_expected_cycles(duration_s: u64, interval_us: u64) -> u64 {
    (duration_s * 1_000_000).checked_div(interval_us).unwrap_or(0)
}

/// cyclictest's missed (silently skipped) releases: `expected − cycles`. Signed: start-up and
/// shut-down make it a few cycles off either way.
pub fn ct_missed(expected: u64, cycles: u64) -> i64 {
    expected as i64 - cycles as i64
}

/// Pipeline trigger of the estimator, controller and actuator-writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    Time,
    Event,
}

impl Trigger {
    pub fn as_str(self) -> &'static str {
        match self {
            Trigger::Time => "time",
            Trigger::Event => "event",
        }
    }
}

/// Which stage cyclictest is compared with in a window (it runs on that stage's CPU).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Compared {
    Plant,
    SensorReader,
}

impl Compared {
    pub fn stage(self) -> &'static str {
        match self {
            Compared::Plant => "plant",
            Compared::SensorReader => "sensor-reader",
        }
    }
}

/// The windows' (trigger, compared stage). With both triggers, windows come in adjacent
/// (time, event) pairs that share the compared stage/CPU, and the CPU swaps from pair to pair:
/// (time, plant), (event, plant), (time, sensor), (event, sensor), … so neither trigger is
/// tied to one CPU and both see the same machine phase. With one trigger the CPU swaps every
/// window.
pub fn plan_windows(windows: usize, triggers: &[Trigger]) -> Vec<(Trigger, Compared)> {
    let cpu = |k: usize| {
        if k.is_multiple_of(2) {
            Compared::Plant
        } else {
            Compared::SensorReader
        }
    };
    (0..windows)
        .map(|i| match triggers {
            [] => (Trigger::Time, cpu(i)),
            [t] => (*t, cpu(i)),
            ts => (ts[i % ts.len()], cpu(i / ts.len())),
        })
        .collect()
}

fn section_of(line: &str) -> Option<&str> {
    let l = line.trim();
    if l.starts_with("[[") {
        return Some(l.trim_start_matches('[').split(']').next().unwrap_or("").trim());
    }
    l.strip_prefix('[').map(|rest| rest.split(']').next().unwrap_or("").trim())
}

fn key_of(line: &str) -> Option<&str> {
    let l = line.trim_start();
    if l.starts_with('#') || l.starts_with('[') {
        return None;
    }
    let (k, _) = l.split_once('=')?;
    Some(k.trim().trim_matches('"'))
}

/// Rewrites a launch.toml so every stage runs with `trigger`: sets (or inserts)
/// `trigger = "…"` in `[pipeline]` and rewrites any per-stage `trigger` override in
/// `[stages.*]`. Everything else is kept byte for byte. Adds a `[pipeline]` table if missing.
pub fn set_trigger(config: &str, trigger: Trigger) -> String {
    let new_line = format!("trigger = \"{}\"", trigger.as_str());
    let mut out: Vec<String> = Vec::new();
    let mut section = String::new();
    let mut pipeline_seen = false;
    let mut pipeline_set = false;
    let mut pipeline_end: Option<usize> = None; // index in `out` after the last line of [pipeline]
    for line in config.lines() {
        if let Some(s) = section_of(line) {
            if section == "pipeline" && !pipeline_set {
                pipeline_end = Some(last_content(&out));
            }
            section = s.to_string();
            if section == "pipeline" {
                pipeline_seen = true;
            }
            out.push(line.to_string());
            continue;
        }
        if key_of(line) == Some("trigger") && (section == "pipeline" || section.starts_with("stages.")) {
            let indent: String = line.chars().take_while(|c| c.is_whitespace()).collect();
            let comment =
                line.find('#').filter(|&i| !line[..i].contains('"') || line[..i].matches('"').count() % 2 == 0);
            let tail = comment.map(|i| format!("  {}", &line[i..])).unwrap_or_default();
            out.push(format!("{indent}{new_line}{tail}"));
            if section == "pipeline" {
                pipeline_set = true;
            }
            continue;
        }
        out.push(line.to_string());
    }
    if section == "pipeline" && !pipeline_set {
        pipeline_end = Some(last_content(&out));
    }
    if !pipeline_set {
        match (pipeline_seen, pipeline_end) {
            (true, Some(at)) => out.insert(at, new_line),
            _ => {
                // No [pipeline] table: put one first (before any table, after leading comments).
                let at = out.iter().position(|l| section_of(l).is_some()).unwrap_or(out.len());
                out.insert(at, String::new());
                out.insert(at, new_line);
                out.insert(at, "[pipeline]".to_string());
            }
        }
    }
    let mut s = out.join("\n");
    if config.ends_with('\n') || !config.contains('\n') {
        s.push('\n');
    }
    s
}

/// Index just after the last non-blank, non-comment line of `out` (where a key can go).
fn last_content(out: &[String]) -> usize {
    out.iter()
        .rposition(|l| {
            let t = l.trim();
            !t.is_empty() && !t.starts_with('#')
        })
        .map_or(out.len(), |i| i + 1)
}

/// Reads an integer `key` of table `[section]` from TOML text (a simple line reader: enough
/// for launch.toml's `core = 0`, `priority = 85`, `period_us = 500`). `None` if absent.
pub fn toml_get_int(config: &str, section: &str, key: &str) -> Option<i64> {
    let mut cur = String::new();
    for line in config.lines() {
        if let Some(s) = section_of(line) {
            cur = s.replace('"', "");
            continue;
        }
        if cur == section && key_of(line) == Some(key) {
            let v = line.split_once('=')?.1;
            let v = v.split('#').next()?.trim().replace('_', "");
            return v.parse().ok();
        }
    }
    None
}

/// HDR summary of one histogram in `report.json` (ns): the pipeline's own summary type.
pub use backdrive_rt::histo::Summary as HdrSummary;

/// The per-stage fields of `report.json` the benchmark uses.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageReport {
    pub core: Option<i64>,
    pub priority: Option<i64>,
    pub trigger: Option<String>,
    pub wakeup: Option<HdrSummary>,
    pub cycles: u64,
    pub missed_releases: u64,
    pub miss_events: u64,
    pub wakeups_over_100us: u64,
    pub wakeups_over_period: u64,
    /// Event/spin stages: cycles run on the stage's own deadline timer.
    pub deadline_wakes: u64,
    /// `true` if every `rt_setup` step reported `Ok`.
    pub rt_ok: bool,
}

/// Why `report.json` does not give the benchmark's fields ([`PipelineReport::from_json`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReportError {
    /// Not a report (`backdrive-report` says why as text for now).
    Parse(String),
    /// The plant wrote no stats.
    NoPlantMisses,
}

impl std::fmt::Display for ReportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReportError::Parse(e) => write!(f, "{e}"),
            ReportError::NoPlantMisses => write!(f, "report.json: no plant_observed_misses"),
        }
    }
}

impl std::error::Error for ReportError {}

/// The fields of `report.json` the benchmark uses.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PipelineReport {
    pub cycles: u64,
    pub duration_s: f64,
    pub period_ns: u64,
    pub plant_observed_misses: u64,
    pub plant_observed_miss_events: Option<u64>,
    pub plant_observed_longest_burst: Option<u64>,
    pub stages: std::collections::BTreeMap<String, StageReport>,
    /// Sensor read → actuator write (None: empty or absent).
    pub end_to_end: Option<HdrSummary>,
    /// Real time: sensor sample → command applied by the drive (None: empty or absent).
    pub actuation_delay: Option<HdrSummary>,
    /// `pipeline.actuation_delay_us`, the loop model's assumption.
    pub actuation_delay_assumed_us: Option<u64>,
}

impl PipelineReport {
    /// Parses `report.json` (the typed [`Report`]) and takes the benchmark's fields from it.
    pub fn from_json(text: &str) -> Result<Self, ReportError> {
        Self::of(&Report::from_json(text).map_err(|e| ReportError::Parse(e.to_string()))?)
    }

    /// The benchmark's fields of a run's report (Err: the plant wrote no stats).
    pub fn of(rep: &Report) -> Result<Self, ReportError> {
        let nonempty = |s: Option<HdrSummary>| s.filter(|s| s.count > 0);
        let plant = rep.plant.as_ref();
        let mut r = PipelineReport {
            cycles: rep.cycles,
            duration_s: rep.duration_s,
            period_ns: rep.period_ns,
            plant_observed_misses: rep
                .plant_observed_misses
                .or(plant.map(|p| p.plant_observed_misses))
                .ok_or(ReportError::NoPlantMisses)?,
            plant_observed_miss_events: plant.map(|p| p.plant_observed_miss_events),
            plant_observed_longest_burst: plant.map(|p| p.plant_observed_longest_burst),
            stages: Default::default(),
            end_to_end: nonempty(rep.end_to_end_ns),
            actuation_delay: nonempty(rep.actuation_delay.as_ref().and_then(|a| a.measured_ns)),
            actuation_delay_assumed_us: rep.actuation_delay.as_ref().map(|a| a.assumed_us),
        };
        for (id, s) in rep.stages.iter() {
            let c = &s.counters;
            let rt = &s.rt_setup;
            let rt_ok =
                [&rt.affinity, &rt.sched_fifo, &rt.mlockall, &rt.dma_latency].iter().all(|x| matches!(x, Some(Ok(()))));
            r.stages.insert(
                id.name().to_string(),
                StageReport {
                    core: s.core.map(|x| x as i64),
                    priority: s.priority.map(i64::from),
                    trigger: s.trigger.map(|t| trigger_name(t).to_string()),
                    wakeup: Some(s.timing.wakeup_latency_ns),
                    cycles: c.cycles,
                    missed_releases: c.missed_releases,
                    miss_events: c.miss_events,
                    wakeups_over_100us: c.wakeups_over_100us,
                    wakeups_over_period: c.wakeups_over_period,
                    deadline_wakes: c.deadline_wakes,
                    rt_ok,
                },
            );
        }
        Ok(r)
    }
}

/// A trigger as `launch.toml` and `report.json` spell it.
pub fn trigger_name(t: backdrive_report::Trigger) -> &'static str {
    use backdrive_report::Trigger as T;
    match t {
        T::Time => "time",
        T::Event => "event",
        T::Spin => "spin",
    }
}

#[cfg(test)]
mod tests;

/// A percentile bootstrap interval of the mean of `xs` (paired differences, one per swap):
/// `resamples` resamplings with replacement, drawn from a fixed-seed xorshift generator (the
/// same data give the same interval), and the `(1 − level)/2` and `(1 + level)/2` quantiles of
/// their means. None for no data.
pub fn bootstrap_mean_interval(xs: &[f64], resamples: usize, level: f64, seed: u64) -> Option<(f64, f64)> {
    if xs.is_empty() || resamples == 0 {
        return None;
    }
    let mut state = seed.max(1);
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let n = xs.len();
    let mut means: Vec<f64> =
        (0..resamples).map(|_| (0..n).map(|_| xs[(next() % n as u64) as usize]).sum::<f64>() / n as f64).collect();
    means.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| means[((q * (resamples - 1) as f64).round() as usize).min(resamples - 1)];
    Some((at((1.0 - level) / 2.0), at((1.0 + level) / 2.0)))
}
