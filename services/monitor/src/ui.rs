//! Rendering one frame of a [`Snapshot`] (no I/O: the caller's terminal or a test buffer).

use crate::app::App;
use crate::model::{Percentiles, Snapshot};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Paragraph, Row, Sparkline, Table};
use ratatui::Frame;

/// µs with one decimal, from ns.
fn us(ns: u64) -> String {
    format!("{:.1}", ns as f64 / 1000.0)
}

/// "p50 / p99 / max" in µs, or "-" for an empty window.
fn triple(p: &Option<Percentiles>) -> String {
    match p {
        Some(p) => format!("{} / {} / {}", us(p.p50_ns), us(p.p99_ns), us(p.max_ns)),
        None => "-".into(),
    }
}

fn opt(v: Option<usize>) -> String {
    v.map_or("-".into(), |c| c.to_string())
}

/// Draws the whole monitor: header, stage table, plant and swap lines, the two trends, the
/// footer (keys, and the error of the last poll if any).
pub fn render(f: &mut Frame, app: &App) {
    // the table as tall as its rows (a border, the header, one row per process); the trends
    // share the rest
    let rows = app.snapshot.as_ref().map_or(1, |s| s.stages.len()) as u16;
    let [header, table, lines, angle, torque, footer] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(rows + 3),
        Constraint::Length(2),
        Constraint::Min(3),
        Constraint::Min(3),
        Constraint::Length(1),
    ])
    .areas(f.area());
    match &app.snapshot {
        Some(s) => {
            f.render_widget(Paragraph::new(header_line(s)), header);
            render_table(f, table, s);
            f.render_widget(Paragraph::new(status_lines(s)), lines);
            render_trend(f, angle, "joint angle", "rad", &s.angle_rad, s.trend_period_ms);
            render_trend(f, torque, "motor torque", "Nm", &s.torque_nm, s.trend_period_ms);
        }
        None => f.render_widget(Paragraph::new("waiting for the launcher's first status…"), header),
    }
    let mut foot = vec![Span::styled(" q ", Style::new().add_modifier(Modifier::REVERSED)), Span::raw(" quit  ")];
    if let Some(e) = &app.error {
        foot.push(Span::styled(e.clone(), Style::new().fg(Color::Red).add_modifier(Modifier::BOLD)));
    } else {
        foot.push(Span::raw("read-only; polls the launcher's control socket"));
    }
    f.render_widget(Paragraph::new(Line::from(foot)), footer);
}

fn header_line(s: &Snapshot) -> Line<'static> {
    Line::from(vec![
        Span::styled("backdrive monitor", Style::new().add_modifier(Modifier::BOLD)),
        Span::raw(format!(
            "  {} clock, {} µs period, up {:.1} s, launcher pid {}  {}",
            s.clock, s.period_us, s.uptime_s, s.launcher_pid, s.run_dir
        )),
    ])
}

fn render_table(f: &mut Frame, area: Rect, s: &Snapshot) {
    let header = Row::new([
        "stage",
        "pid",
        "core",
        "cpu",
        "prio",
        "cycles",
        "wake-up 1 s p50/p99/max µs",
        "since start p50/p99/max µs",
        "misses",
        "stale",
        "state",
    ])
    .style(Style::new().add_modifier(Modifier::BOLD));
    let rows = s.stages.iter().map(|st| {
        let miss_style = if st.missed_releases > 0 { Style::new().fg(Color::Yellow) } else { Style::new() };
        Row::new(vec![
            ratatui::widgets::Cell::from(st.name.clone()),
            st.pid.to_string().into(),
            opt(st.core).into(),
            opt(st.loop_cpu).into(),
            st.priority.to_string().into(),
            st.cycles.to_string().into(),
            triple(&st.wakeup_last_s).into(),
            triple(&st.wakeup_since_start).into(),
            ratatui::widgets::Cell::from(st.missed_releases.to_string()).style(miss_style),
            st.stale_inputs.to_string().into(),
            st.state.clone().into(),
        ])
    });
    let widths = [
        Constraint::Length(15),
        Constraint::Length(8),
        Constraint::Length(4),
        Constraint::Length(4),
        Constraint::Length(4),
        Constraint::Length(9),
        Constraint::Length(26),
        Constraint::Length(26),
        Constraint::Length(7),
        Constraint::Length(7),
        Constraint::Min(8),
    ];
    f.render_widget(Table::new(rows, widths).header(header).block(Block::bordered().title(" stages ")), area);
}

fn status_lines(s: &Snapshot) -> Vec<Line<'static>> {
    let plant = match &s.plant {
        Some(p) => format!(
            "plant: {} misses observed on the command stream, {} watchdog trips",
            p.observed_misses, p.watchdog_trips
        ),
        None => "plant: not running".into(),
    };
    let swap = match &s.swap {
        Some(w) => format!(
            "estimator: generation g{} active; swap: {} ({} swapped, {} rolled back, {} restarts)",
            w.active_generation, w.state, w.swaps_ok, w.swaps_rolled_back, w.restarts
        ),
        None => "estimator: hot-swap unavailable in this run".into(),
    };
    vec![Line::from(plant), Line::from(swap)]
}

/// A sparkline of `values` scaled to their own range; the title gives the latest value and the
/// range.
fn render_trend(f: &mut Frame, area: Rect, name: &str, unit: &str, values: &[f64], period_ms: u64) {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let title = match finite.last() {
        Some(last) => format!(
            " {name}: {last:+.4} {unit} (range {lo:+.4} … {hi:+.4}, last {:.1} s) ",
            values.len() as f64 * period_ms as f64 / 1000.0
        ),
        None => format!(" {name}: no samples yet "),
    };
    let span = (hi - lo).max(1e-12);
    let width = area.width.saturating_sub(2) as usize;
    let data: Vec<u64> = values
        .iter()
        .skip(values.len().saturating_sub(width))
        .map(|v| if v.is_finite() { 1 + ((v - lo) / span * 99.0).round() as u64 } else { 0 })
        .collect();
    f.render_widget(Sparkline::default().block(Block::bordered().title(title)).data(data).max(100), area);
}
