//! PNG figures for run reports: time-series line plots, multi-panel figures and
//! scatter plots with fitted lines, drawn with `plotters`' bitmap backend.
//!
//! Text (titles, tick labels, axis labels, legends) is drawn with a TrueType
//! font that is looked up at run time (pure Rust via `ab_glyph`; nothing is
//! needed at build time and no X server is used). When no usable font is found
//! the figure is still drawn — axes, grid and data — but without any text, and
//! [`PlotOutcome::text_rendered`] is `false`.
//!
//! Font lookup order: the file named by the `BACKDRIVE_PLOT_FONT` environment
//! variable, a list of well-known paths (DejaVu, Liberation, Noto, FreeFont, …),
//! then a shallow walk of `/usr/share/fonts` and `/usr/local/share/fonts` for
//! `*.ttf`/`*.otf` (regular sans faces preferred). The lookup runs once per
//! process.

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::Ranged;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontStyle;

/// One data series of a panel. `xs` and `ys` are paired index by index (extra
/// elements of the longer one are ignored); non-finite points are skipped, and
/// break a line into separate pieces.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    pub style: SeriesStyle,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SeriesStyle {
    /// Solid line through the points in order.
    Line,
    /// Dashed line through the points in order.
    Dashed,
    /// Unconnected filled markers (scatter plot).
    Points,
}

/// One set of axes. An empty `title`, `x_label` or `y_label` is not drawn.
#[derive(Clone, Debug, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Custom x ticks (position, label), e.g. the percentiles of a log(1/(1−p)) axis; empty:
    /// evenly spaced numeric ticks.
    pub x_ticks: Vec<(f64, String)>,
}

/// A whole image: panels laid out row by row on a grid.
#[derive(Clone, Debug)]
pub struct Figure {
    /// Drawn above all panels; empty for none.
    pub title: String,
    pub panels: Vec<Panel>,
    /// grid: (rows, cols). `(0, _)`/`(_, 0)` picks a near-square grid; a grid
    /// too small for the panels gets extra rows.
    pub grid: (usize, usize),
    /// Width and height of the PNG in pixels (each 16..=16384).
    pub size_px: (u32, u32),
}

/// What [`render_png`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotOutcome {
    /// `false` when no font could be loaded (or text was turned off) and the
    /// figure was drawn without titles, tick labels, axis labels or legends.
    pub text_rendered: bool,
    /// The font file used for the text, if any.
    pub font_path: Option<PathBuf>,
}

impl Series {
    pub fn new(name: impl Into<String>, xs: Vec<f64>, ys: Vec<f64>, style: SeriesStyle) -> Self {
        Series { name: name.into(), xs, ys, style }
    }
    pub fn line(name: impl Into<String>, xs: Vec<f64>, ys: Vec<f64>) -> Self {
        Self::new(name, xs, ys, SeriesStyle::Line)
    }
    pub fn dashed(name: impl Into<String>, xs: Vec<f64>, ys: Vec<f64>) -> Self {
        Self::new(name, xs, ys, SeriesStyle::Dashed)
    }
    pub fn points(name: impl Into<String>, xs: Vec<f64>, ys: Vec<f64>) -> Self {
        Self::new(name, xs, ys, SeriesStyle::Points)
    }
}

impl Panel {
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
        series: Vec<Series>,
    ) -> Self {
        Panel { title: title.into(), x_label: x_label.into(), y_label: y_label.into(), series, x_ticks: Vec::new() }
    }
}

impl Figure {
    /// A figure with one panel.
    pub fn single(panel: Panel, size_px: (u32, u32)) -> Self {
        Figure { title: String::new(), panels: vec![panel], grid: (1, 1), size_px }
    }
}

/// Least-squares line `y = slope * x + intercept` through the finite points
/// ([`backdrive_ident::least_squares`] with regressors `[x, 1]`). `None` with fewer than two
/// distinct x values.
pub fn linear_fit(xs: &[f64], ys: &[f64]) -> Option<(f64, f64)> {
    let (rows, targets): (Vec<[f64; 2]>, Vec<f64>) =
        xs.iter().zip(ys).filter(|(x, y)| x.is_finite() && y.is_finite()).map(|(&x, &y)| ([x, 1.0], y)).unzip();
    let [slope, intercept] = backdrive_ident::least_squares(&rows, &targets).ok()?.coefs;
    (slope.is_finite() && intercept.is_finite()).then_some((slope, intercept))
}

/// The font file registered for plot text, looking it up on first call.
/// `None` when no usable font exists on this machine.
pub fn plot_font() -> Option<&'static Path> {
    static FONT: OnceLock<Option<PathBuf>> = OnceLock::new();
    FONT.get_or_init(find_and_register_font).as_deref()
}

/// Why a figure was not rendered ([`render_png`]).
#[derive(Debug)]
pub enum PlotError {
    /// The figure's size is outside 16..=16384 px on a side.
    Size {
        w: u32,
        h: u32,
    },
    /// The plotting library panicked (caught).
    Panicked,
    /// The plotting library failed to draw; its errors are generic over the backend, so their
    /// text is kept.
    Draw(String),
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    Encode {
        path: PathBuf,
        source: png::EncodingError,
    },
}

impl std::fmt::Display for PlotError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PlotError::Size { w, h } => write!(f, "plot: size {w}x{h} px out of range (16..=16384 each)"),
            PlotError::Panicked => write!(f, "plot: renderer panicked"),
            PlotError::Draw(e) => write!(f, "plot: {e}"),
            PlotError::Create { path, source } => write!(f, "plot: writing {}: {source}", path.display()),
            PlotError::Encode { path, source } => write!(f, "plot: writing {}: {source}", path.display()),
        }
    }
}

impl std::error::Error for PlotError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            PlotError::Create { source, .. } => Some(source),
            PlotError::Encode { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Draws `fig` and writes it to `path` as PNG (whatever the extension).
/// Never fails for lack of a font: see [`PlotOutcome::text_rendered`].
pub fn render_png(fig: &Figure, path: &Path) -> Result<PlotOutcome, PlotError> {
    render_png_opts(fig, path, true)
}

/// As [`render_png`] but never draws text, even when a font is available.
pub fn render_png_without_text(fig: &Figure, path: &Path) -> Result<PlotOutcome, PlotError> {
    render_png_opts(fig, path, false)
}

fn render_png_opts(fig: &Figure, path: &Path, want_text: bool) -> Result<PlotOutcome, PlotError> {
    let (w, h) = fig.size_px;
    if !(16..=16384).contains(&w) || !(16..=16384).contains(&h) {
        return Err(PlotError::Size { w, h });
    }
    let font = if want_text { plot_font() } else { None };
    let text = font.is_some();
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    // Rendering bugs in a plotting library must not take the launcher down.
    let drawn = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| draw_figure(fig, &mut buf, text)));
    match drawn {
        Ok(r) => r?,
        Err(_) => return Err(PlotError::Panicked),
    }
    write_png(path, &buf, w, h)?;
    Ok(PlotOutcome { text_rendered: text, font_path: font.map(Path::to_path_buf) })
}

fn write_png(path: &Path, rgb: &[u8], w: u32, h: u32) -> Result<(), PlotError> {
    let file = std::fs::File::create(path).map_err(|source| PlotError::Create { path: path.to_path_buf(), source })?;
    let err = |source| PlotError::Encode { path: path.to_path_buf(), source };
    let mut enc = png::Encoder::new(BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(rgb).map_err(err)?;
    writer.finish().map_err(err)?;
    Ok(())
}

// ---------------------------------------------------------------------------
// Fonts

const FONT_FAMILY: &str = "sans-serif";

const WELL_KNOWN_FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/liberation2/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/noto/NotoSans-Regular.ttf",
    "/usr/share/fonts/noto/NotoSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/usr/share/fonts/truetype/ubuntu/Ubuntu-R.ttf",
    "/usr/share/fonts/truetype/msttcorefonts/Arial.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

const FONT_DIRS: &[&str] = &["/usr/share/fonts", "/usr/local/share/fonts"];

fn find_and_register_font() -> Option<PathBuf> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(p) = std::env::var_os("BACKDRIVE_PLOT_FONT") {
        candidates.push(PathBuf::from(p));
    }
    candidates.extend(WELL_KNOWN_FONTS.iter().map(PathBuf::from));
    for p in candidates {
        if try_register(&p) {
            return Some(p);
        }
    }
    let mut found = Vec::new();
    let mut budget = 5000usize;
    for dir in FONT_DIRS {
        walk_fonts(Path::new(dir), 4, &mut budget, &mut found);
    }
    found.retain(|p| font_score(p).is_some());
    found.sort_by(|a, b| font_score(b).cmp(&font_score(a)).then_with(|| a.cmp(b)));
    found.into_iter().find(|p| try_register(p))
}

fn walk_fonts(dir: &Path, depth: usize, budget: &mut usize, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<_> = entries.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        if *budget == 0 {
            return;
        }
        *budget -= 1;
        let p = e.path();
        let Ok(ft) = e.file_type() else { continue };
        if ft.is_dir() {
            if depth > 0 {
                walk_fonts(&p, depth - 1, budget, out);
            }
        } else {
            let ext = p.extension().and_then(|s| s.to_str()).map(str::to_ascii_lowercase);
            if matches!(ext.as_deref(), Some("ttf") | Some("otf")) {
                out.push(p);
            }
        }
    }
}

/// Higher is better; `None` for faces unsuited to plot labels.
fn font_score(p: &Path) -> Option<i32> {
    let name = p.file_name()?.to_str()?.to_ascii_lowercase();
    const UNSUITED: &[&str] = &["emoji", "symbol", "math", "dingbat", "icon", "awesome", "wingding", "braille"];
    if UNSUITED.iter().any(|w| name.contains(w)) {
        return None;
    }
    let mut s = 0;
    if name.contains("sans") {
        s += 20;
    } else if name.contains("serif") {
        s -= 5;
    }
    if name.contains("regular") {
        s += 5;
    }
    for w in ["bold", "italic", "oblique", "light", "thin", "black", "heavy", "medium", "semi", "condensed", "narrow"] {
        if name.contains(w) {
            s -= 10;
        }
    }
    if name.contains("mono") {
        s -= 8;
    }
    Some(s)
}

fn try_register(p: &Path) -> bool {
    let Ok(meta) = std::fs::metadata(p) else {
        return false;
    };
    if !meta.is_file() || meta.len() < 1024 || meta.len() > 64 << 20 {
        return false;
    }
    let Ok(bytes) = std::fs::read(p) else {
        return false;
    };
    // TrueType / OpenType magic, checked before leaking anything.
    let magic_ok = matches!(bytes.get(..4), Some([0, 1, 0, 0]) | Some(b"true") | Some(b"OTTO") | Some(b"typ1"));
    if !magic_ok {
        return false;
    }
    // plotters keeps a 'static reference; this happens at most a few times per process.
    let leaked: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, leaked).is_ok()
}

// ---------------------------------------------------------------------------
// Drawing

/// Tableau-10 colours: distinct, print well, familiar from paper figures.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

fn de<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

fn grid_for(fig: &Figure) -> (usize, usize) {
    let n = fig.panels.len().max(1);
    let (rows, cols) = fig.grid;
    if rows == 0 || cols == 0 {
        let cols = (n as f64).sqrt().ceil() as usize;
        return (n.div_ceil(cols), cols);
    }
    if rows * cols < n {
        return (n.div_ceil(cols), cols);
    }
    (rows, cols)
}

fn draw_figure(fig: &Figure, buf: &mut [u8], text: bool) -> Result<(), PlotError> {
    let (w, h) = fig.size_px;
    let root = BitMapBackend::with_buffer(buf, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(de)?;
    let (rows, cols) = grid_for(fig);
    let cell = ((w as f64 / cols as f64) * (h as f64 / rows as f64)).sqrt();
    let base_font = (cell / 28.0).clamp(11.0, 20.0);
    let area = if text && !fig.title.trim().is_empty() {
        let fs = (base_font * 1.4).min(h as f64 / 8.0).max(8.0);
        let (band, rest) = root.split_vertically((fs * 1.8).round() as u32);
        draw_centered(&band, &fig.title, fs)?;
        rest
    } else {
        root.clone()
    };
    let cells = area.split_evenly((rows, cols));
    for (panel, cell) in fig.panels.iter().zip(cells.iter()) {
        draw_panel(cell, panel, text, base_font)?;
    }
    root.present().map_err(de)?;
    Ok(())
}

/// Text centred in `area`. (plotters' ab_glyph path puts glyphs about a
/// quarter of the font size above the requested anchor; compensate.)
fn draw_centered<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, text: &str, font_px: f64) -> Result<(), PlotError> {
    let (w, h) = area.dim_in_pixel();
    let style = TextStyle::from((FONT_FAMILY, font_px).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
    let y = h as i32 / 2 + (font_px * 0.25).round() as i32;
    area.draw_text(text, &style, (w as i32 / 2, y)).map_err(de)
}

/// Values beyond this are treated like NaN (their spans would overflow).
const MAX_ABS: f64 = 1e300;

fn usable(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_ABS
}

/// Usable (x, y) pairs of a series, split where unusable values occur.
fn finite_runs(s: &Series) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut cur = Vec::new();
    for (&x, &y) in s.xs.iter().zip(&s.ys) {
        if usable(x) && usable(y) {
            cur.push((x, y));
        } else if !cur.is_empty() {
            runs.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        runs.push(cur);
    }
    runs
}

/// Data range with a small margin; sensible for empty, single-valued and
/// extreme data.
fn padded_range(mut lo: f64, mut hi: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return (0.0, 1.0);
    }
    // Keep spans representable.
    lo = lo.max(-MAX_ABS);
    hi = hi.min(MAX_ABS);
    let span = hi - lo;
    let mag = lo.abs().max(hi.abs());
    if span <= mag * 1e-12 || span == 0.0 {
        let half = if mag > 0.0 { mag * 0.1 } else { 1.0 };
        return (lo - half, hi + half);
    }
    let m = span * 0.05;
    (lo - m, hi + m)
}

fn panel_ranges(runs: &[Vec<Vec<(f64, f64)>>]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in runs.iter().flatten().flatten() {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    (padded_range(x0, x1), padded_range(y0, y1))
}

/// Reduces a run to what can be seen at `width` pixel columns: for runs with
/// non-decreasing x, first/min/max/last of each column (M4); otherwise drops
/// consecutive points falling in the same pixel.
fn decimate_line(run: Vec<(f64, f64)>, xr: (f64, f64), yr: (f64, f64), width: usize, height: usize) -> Vec<(f64, f64)> {
    if run.len() <= 4 * width.max(1) {
        return run;
    }
    let sx = width.max(1) as f64 / (xr.1 - xr.0);
    let sy = height.max(1) as f64 / (yr.1 - yr.0);
    let col = |x: f64| ((x - xr.0) * sx).floor() as i64;
    let monotonic = run.windows(2).all(|w| w[1].0 >= w[0].0);
    let mut out = Vec::with_capacity(4 * width + 4);
    if monotonic {
        let mut i = 0;
        while i < run.len() {
            let c = col(run[i].0);
            let mut j = i;
            let (mut imin, mut imax) = (i, i);
            while j < run.len() && col(run[j].0) == c {
                if run[j].1 < run[imin].1 {
                    imin = j;
                }
                if run[j].1 > run[imax].1 {
                    imax = j;
                }
                j += 1;
            }
            let mut idx = [i, imin, imax, j - 1];
            idx.sort_unstable();
            let mut last = usize::MAX;
            for k in idx {
                if k != last {
                    out.push(run[k]);
                    last = k;
                }
            }
            i = j;
        }
    } else {
        let pix = |p: (f64, f64)| (col(p.0), ((p.1 - yr.0) * sy).floor() as i64);
        let mut last = None;
        for (k, &p) in run.iter().enumerate() {
            let q = pix(p);
            if last != Some(q) || k + 1 == run.len() {
                out.push(p);
                last = Some(q);
            }
        }
    }
    out
}

/// Keeps one marker per pixel.
fn decimate_points(
    pts: Vec<(f64, f64)>,
    xr: (f64, f64),
    yr: (f64, f64),
    width: usize,
    height: usize,
) -> Vec<(f64, f64)> {
    if pts.len() <= 2000 {
        return pts;
    }
    let sx = width.max(1) as f64 / (xr.1 - xr.0);
    let sy = height.max(1) as f64 / (yr.1 - yr.0);
    let mut seen = std::collections::HashSet::with_capacity(pts.len().min(width * height));
    pts.into_iter()
        .filter(|p| seen.insert((((p.0 - xr.0) * sx).floor() as i64, ((p.1 - yr.0) * sy).floor() as i64)))
        .collect()
}

/// A polyline `lw` pixels wide, drawn as shifted 1-pixel lines: plotters'
/// wide paths use unlimited miter joins, which spike on noisy data.
fn draw_polyline<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    pix: &[(i32, i32)],
    color: RGBColor,
    lw: u32,
    dashes: Option<(i32, i32)>,
) -> Result<(), PlotError> {
    let lo = -((lw as i32 - 1) / 2);
    let hi = lo + lw as i32 - 1;
    for dx in lo..=hi {
        for dy in lo..=hi {
            let pts = pix.iter().map(|&(x, y)| (x + dx, y + dy));
            match dashes {
                None => area.draw(&PathElement::new(pts.collect::<Vec<_>>(), color.stroke_width(1))),
                Some((d, g)) => area.draw(&DashedPathElement::new(pts, d, g, color.stroke_width(1))),
            }
            .map_err(de)?;
        }
    }
    Ok(())
}

/// Picks the plot corner holding the fewest data points for the legend.
fn legend_corner(runs: &[Vec<Vec<(f64, f64)>>], xr: (f64, f64), yr: (f64, f64)) -> SeriesLabelPosition {
    let mut counts = [0usize; 4]; // UR, UL, LR, LL
    let total: usize = runs.iter().flatten().map(Vec::len).sum();
    let stride = (total / 20_000).max(1);
    for (k, &(x, y)) in runs.iter().flatten().flatten().enumerate() {
        if k % stride != 0 {
            continue;
        }
        let u = (x - xr.0) / (xr.1 - xr.0);
        let v = (y - yr.0) / (yr.1 - yr.0);
        let right = u >= 0.55;
        let left = u <= 0.45;
        let top = v >= 0.6;
        let bottom = v <= 0.4;
        if top && right {
            counts[0] += 1;
        }
        if top && left {
            counts[1] += 1;
        }
        if bottom && right {
            counts[2] += 1;
        }
        if bottom && left {
            counts[3] += 1;
        }
    }
    let best = (0..4).min_by_key(|&i| (counts[i], i)).unwrap_or(0);
    match best {
        0 => SeriesLabelPosition::UpperRight,
        1 => SeriesLabelPosition::UpperLeft,
        2 => SeriesLabelPosition::LowerRight,
        _ => SeriesLabelPosition::LowerLeft,
    }
}

/// Tick labels with one number of decimals per axis (enough for every tick),
/// in scientific notation for very large or very small magnitudes.
struct TickFormat {
    exp: i32,
    decimals: usize,
}

impl TickFormat {
    fn new(ticks: &[f64], range: (f64, f64)) -> Self {
        let mag = range.0.abs().max(range.1.abs());
        let exp = if mag >= 1e5 || (mag > 0.0 && mag < 1e-3) { mag.log10().floor() as i32 } else { 0 };
        let scale = 10f64.powi(exp);
        let step = ticks.windows(2).map(|w| (w[1] - w[0]).abs()).fold(f64::INFINITY, f64::min);
        let step = if step.is_finite() && step > 0.0 { step / scale } else { (range.1 - range.0).abs() / scale };
        let mut decimals = 0;
        while decimals < 9 {
            let f = 10f64.powi(decimals as i32);
            let ok = ticks.iter().all(|&t| ((t / scale * f).round() / f - t / scale).abs() <= step * 1e-3);
            if ok {
                break;
            }
            decimals += 1;
        }
        TickFormat { exp, decimals }
    }

    fn format(&self, v: f64, step_hint: f64) -> String {
        let v = if v.abs() < step_hint * 1e-6 { 0.0 } else { v };
        if self.exp == 0 {
            format!("{:.*}", self.decimals, v)
        } else {
            if v == 0.0 {
                return "0".to_string();
            }
            let m = v / 10f64.powi(self.exp);
            format!("{:.*}e{}", self.decimals, m, self.exp)
        }
    }
}

fn draw_panel<DB: DrawingBackend>(
    cell: &DrawingArea<DB, Shift>,
    panel: &Panel,
    text: bool,
    font_px: f64,
) -> Result<(), PlotError> {
    let runs: Vec<Vec<Vec<(f64, f64)>>> = panel.series.iter().map(finite_runs).collect();
    let (xr, yr) = panel_ranges(&runs);
    let label_font = TextStyle::from((FONT_FAMILY, font_px).into_font());
    let tick_font = TextStyle::from((FONT_FAMILY, font_px * 0.9).into_font());
    let title_px = font_px * 1.15;
    let margin = (font_px * 0.8).round() as u32;
    let cell_all = cell;
    let titled = text && !panel.title.trim().is_empty();
    let (title_band, rest);
    let cell = if titled {
        (title_band, rest) = cell_all.split_vertically((title_px * 1.9).round() as u32);
        draw_centered(&title_band, &panel.title, title_px)?;
        &rest
    } else {
        cell_all
    };
    let (cw, ch) = cell.dim_in_pixel();

    // Tick positions are those plotters' mesh will use for the same ranges.
    let est_plot_w = (cw as f64 * 0.75).max(20.0);
    let est_plot_h = (ch as f64 * 0.7).max(20.0);
    let n_x = ((est_plot_w / (font_px * 6.0)) as usize).clamp(2, 10);
    let n_y = ((est_plot_h / (font_px * 3.0)) as usize).clamp(2, 10);
    let custom_x = !panel.x_ticks.is_empty();
    let xticks: Vec<f64> = if custom_x {
        panel.x_ticks.iter().map(|t| t.0).filter(|x| *x >= xr.0 && *x <= xr.1).collect()
    } else {
        RangedCoordf64::from(xr.0..xr.1).key_points(n_x)
    };
    let yticks = RangedCoordf64::from(yr.0..yr.1).key_points(n_y);
    let xfmt = TickFormat::new(&xticks, xr);
    let yfmt = TickFormat::new(&yticks, yr);
    let xstep = (xr.1 - xr.0).abs();
    let ystep = (yr.1 - yr.0).abs();
    let fmt_x = |v: &f64| match panel.x_ticks.iter().find(|t| t.0 == *v) {
        Some(t) => t.1.clone(),
        None => xfmt.format(*v, xstep),
    };
    let fmt_y = |v: &f64| yfmt.format(*v, ystep);

    let tick_len = (font_px * 0.35).round().max(3.0) as i32;
    let mut builder = ChartBuilder::on(cell);
    builder.margin(margin);
    if titled {
        builder.margin_top(margin / 3);
    }
    if text {
        let text_h = |f: &TextStyle| cell.estimate_text_size("0", f).map(|s| s.1).unwrap_or(font_px as u32);
        let tick_h = text_h(&tick_font);
        let desc_h = text_h(&label_font);
        let max_w = yticks
            .iter()
            .map(|t| cell.estimate_text_size(&fmt_y(t), &tick_font).map(|s| s.0).unwrap_or(0))
            .max()
            .unwrap_or(0);
        let tl = tick_len as u32;
        let gap = (font_px * 0.4) as u32;
        let x_area = tl * 2 + tick_h + if panel.x_label.is_empty() { gap } else { gap * 2 + desc_h };
        let y_area = tl * 2 + max_w + if panel.y_label.is_empty() { gap } else { gap * 2 + desc_h };
        builder.x_label_area_size(x_area).y_label_area_size(y_area);
        // Room for half of the last x tick label right of the plot.
        let last_w = xticks.last().and_then(|t| cell.estimate_text_size(&fmt_x(t), &tick_font).ok()).map_or(0, |s| s.0);
        builder.margin_right(margin.max(last_w / 2 + 4));
    }
    let mut chart = builder.build_cartesian_2d(xr.0..xr.1, yr.0..yr.1).map_err(de)?;

    let grid_style = RGBColor(0, 0, 0).mix(0.12);
    let mut mesh = chart.configure_mesh();
    mesh.x_labels(n_x)
        .y_labels(n_y)
        .light_line_style(TRANSPARENT)
        .bold_line_style(grid_style)
        .axis_style(BLACK)
        // Tick labels are drawn below, so that they can be kept inside the cell.
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .x_label_style(tick_font.clone())
        .y_label_style(tick_font.clone())
        .axis_desc_style(label_font.clone())
        .set_all_tick_mark_size(tick_len);
    if !panel.x_label.is_empty() {
        mesh.x_desc(panel.x_label.as_str());
    }
    if !panel.y_label.is_empty() {
        mesh.y_desc(panel.y_label.as_str());
    }
    if custom_x {
        mesh.disable_x_mesh();
    }
    mesh.draw().map_err(de)?;
    if custom_x {
        // The grid lines at the custom ticks (plotters' mesh would put them elsewhere).
        for t in &xticks {
            chart
                .draw_series(std::iter::once(PathElement::new(vec![(*t, yr.0), (*t, yr.1)], grid_style)))
                .map_err(de)?;
        }
    }

    if text {
        let (bx, by) = cell.get_base_pixel();
        let (cwi, chi) = (cw as i32, ch as i32);
        let dist = 2 * tick_len;
        let xs = tick_font.pos(Pos::new(HPos::Center, VPos::Top));
        for t in &xticks {
            let label = fmt_x(t);
            let tw = cell.estimate_text_size(&label, &tick_font).map_or(0, |s| s.0 as i32);
            let (px, py) = chart.backend_coord(&(*t, yr.0));
            let x = (px - bx).clamp(tw / 2 + 1, (cwi - tw / 2 - 1).max(tw / 2 + 1));
            cell.draw_text(&label, &xs, (x, py - by + dist)).map_err(de)?;
        }
        let ys = tick_font.pos(Pos::new(HPos::Right, VPos::Center));
        let half_h = (font_px * 0.5) as i32;
        for t in &yticks {
            let (px, py) = chart.backend_coord(&(xr.0, *t));
            let y = (py - by).clamp(half_h, (chi - half_h).max(half_h));
            cell.draw_text(&fmt_y(t), &ys, (px - bx - dist, y)).map_err(de)?;
        }
    }

    let (pw, ph) = chart.plotting_area().dim_in_pixel();
    let (pw, ph) = (pw as usize, ph as usize);
    let lw = ((cw as f64 * ch as f64).sqrt() / 280.0).ceil().clamp(1.0, 3.0) as u32;
    let marker_r = (lw + 1).min(5) as i32;
    let dash = (lw * 5) as i32;
    let gap = (lw * 3) as i32;

    let corner = legend_corner(&runs, xr, yr);
    let pa = chart.plotting_area().strip_coord_spec();
    let pa_base = pa.get_base_pixel();
    let mut labelled = false;
    for (i, (s, runs)) in panel.series.iter().zip(runs).enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let stroke = color.stroke_width(lw);
        match s.style {
            SeriesStyle::Line | SeriesStyle::Dashed => {
                for run in runs {
                    if run.len() == 1 {
                        chart
                            .draw_series(std::iter::once(Circle::new(run[0], marker_r, color.filled())))
                            .map_err(de)?;
                        continue;
                    }
                    let run = decimate_line(run, xr, yr, pw, ph);
                    let pix: Vec<(i32, i32)> = run
                        .iter()
                        .map(|p| {
                            let (x, y) = chart.backend_coord(p);
                            (x - pa_base.0, y - pa_base.1)
                        })
                        .collect();
                    let dashes = (s.style == SeriesStyle::Dashed).then_some((dash, gap));
                    draw_polyline(&pa, &pix, color, lw, dashes)?;
                }
            }
            SeriesStyle::Points => {
                let pts: Vec<(f64, f64)> = runs.into_iter().flatten().collect();
                let pts = decimate_points(pts, xr, yr, pw, ph);
                chart.draw_series(pts.into_iter().map(|p| Circle::new(p, marker_r, color.filled()))).map_err(de)?;
            }
        }
        if text && !s.name.is_empty() {
            labelled = true;
            let anno = chart.draw_series(std::iter::empty::<Circle<(f64, f64), i32>>()).map_err(de)?;
            let len = (font_px * 1.8) as i32;
            anno.label(s.name.as_str());
            match s.style {
                SeriesStyle::Line => {
                    anno.legend(move |(x, y)| PathElement::new(vec![(x, y), (x + len, y)], stroke));
                }
                SeriesStyle::Dashed => {
                    anno.legend(move |(x, y)| {
                        DashedPathElement::new(vec![(x, y), (x + len, y)], dash.min(len / 3), gap.min(len / 4), stroke)
                    });
                }
                SeriesStyle::Points => {
                    anno.legend(move |(x, y)| Circle::new((x + len / 2, y), marker_r, color.filled()));
                }
            }
        }
    }

    // Close the box around the plotting area (with text, plotters has drawn
    // the left and bottom axis lines just outside it).
    let (r, b) = (pw as i32 - 1, ph as i32 - 1);
    let edges = if text { vec![(0, 0), (r, 0), (r, b)] } else { vec![(0, b), (0, 0), (r, 0), (r, b), (0, b)] };
    pa.draw(&PathElement::new(edges, BLACK.stroke_width(1))).map_err(de)?;

    if labelled {
        chart
            .configure_series_labels()
            .position(corner)
            .margin((font_px * 0.5) as i32)
            .legend_area_size((font_px * 2.4) as i32)
            .label_font(tick_font)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.4))
            .draw()
            .map_err(de)?;
    }
    Ok(())
}

#[cfg(test)]
#[path = "plot_tests.rs"]
mod tests;
