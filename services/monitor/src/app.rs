//! The monitor's state and event handling, and its two ways of running: the interactive
//! terminal UI ([`run_tui`]) and the headless frames ([`run_frames`]).

use crate::model::Snapshot;
use ratatui::backend::TestBackend;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::Terminal;
use std::time::{Duration, Instant};

/// What a key asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Continue,
    Quit,
}

/// The monitor's state: the last snapshot, and the error of the last poll (the launcher
/// ended or cannot be reached), shown in the footer while the last snapshot stays on screen.
#[derive(Debug, Default)]
pub struct App {
    pub snapshot: Option<Snapshot>,
    pub error: Option<String>,
}

impl App {
    /// `q`, `Q`, Esc and Ctrl-C quit; other keys are ignored (it is read-only).
    pub fn on_key(&mut self, key: KeyEvent) -> Action {
        if key.kind == KeyEventKind::Release {
            return Action::Continue;
        }
        match key.code {
            KeyCode::Char('q' | 'Q') | KeyCode::Esc => Action::Quit,
            KeyCode::Char('c') if key.modifiers.contains(KeyModifiers::CONTROL) => Action::Quit,
            _ => Action::Continue,
        }
    }

    /// The outcome of one poll.
    pub fn update(&mut self, polled: Result<Snapshot, String>) {
        match polled {
            Ok(s) => {
                self.snapshot = Some(s);
                self.error = None;
            }
            Err(e) => self.error = Some(e),
        }
    }
}

/// One frame of `app` rendered into a `width` × `height` buffer, as text (one line per row).
pub fn render_to_string(app: &App, width: u16, height: u16) -> String {
    let mut t = Terminal::new(TestBackend::new(width, height)).expect("a test backend never fails");
    t.draw(|f| crate::ui::render(f, app)).expect("a test backend never fails");
    let buf = t.backend().buffer();
    let mut out = String::new();
    for y in 0..buf.area.height {
        for x in 0..buf.area.width {
            out.push_str(buf[(x, y)].symbol());
        }
        out.push('\n');
    }
    out
}

/// The interactive UI on this terminal: polls `fetch` every `interval`, redraws, quits on
/// `q`. A failed poll (the launch ended) is shown in the footer; the monitor stays until `q`.
/// The terminal is restored on every way out (a panic included, by ratatui's hook).
pub fn run_tui(mut fetch: impl FnMut() -> Result<Snapshot, String>, interval: Duration) -> std::io::Result<()> {
    let mut terminal = ratatui::try_init()?;
    let mut app = App::default();
    let mut next = Instant::now();
    let result = (|| loop {
        if Instant::now() >= next {
            app.update(fetch());
            next = Instant::now() + interval;
        }
        terminal.draw(|f| crate::ui::render(f, &app))?;
        let wait = next.saturating_duration_since(Instant::now()).min(Duration::from_millis(100));
        if event::poll(wait)? {
            if let Event::Key(k) = event::read()? {
                if app.on_key(k) == Action::Quit {
                    return Ok(());
                }
            }
        }
    })();
    ratatui::restore();
    result
}

/// Headless: `frames` frames of `width` × `height`, one every `interval`, each written to
/// `out` followed by a form feed. A failed poll ends it with that error.
pub fn run_frames(
    mut fetch: impl FnMut() -> Result<Snapshot, String>,
    frames: u32,
    interval: Duration,
    (width, height): (u16, u16),
    out: &mut dyn std::io::Write,
) -> Result<(), String> {
    let mut app = App::default();
    for i in 0..frames {
        if i > 0 {
            std::thread::sleep(interval);
        }
        app.update(Ok(fetch()?));
        let frame = render_to_string(&app, width, height);
        write!(out, "{frame}\x0c\n").map_err(|e| format!("cannot write the frame: {e}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::*;

    fn snapshot() -> Snapshot {
        let p = |p50, p99, max| Some(Percentiles { count: 2000, p50_ns: p50, p99_ns: p99, max_ns: max });
        Snapshot {
            launcher_pid: 4242,
            run_dir: "runs/x".into(),
            clock: "realtime".into(),
            period_us: 500,
            uptime_s: 2.5,
            stages: vec![
                StageView {
                    name: "sensor-reader".into(),
                    pid: 31337,
                    core: Some(1),
                    loop_cpu: Some(1),
                    priority: 76,
                    cycles: 5001,
                    wakeup_last_s: p(12_300, 45_600, 78_900),
                    wakeup_since_start: p(11_000, 50_000, 99_000),
                    missed_releases: 3,
                    stale_inputs: 7,
                    state: "running".into(),
                },
                StageView {
                    name: "estimator.g2".into(),
                    pid: 31338,
                    cycles: 17,
                    state: "running".into(),
                    ..Default::default()
                },
            ],
            plant: Some(PlantView { observed_misses: 11, watchdog_trips: 2 }),
            swap: Some(SwapView { active_generation: 2, state: "idle".into(), swaps_ok: 1, ..Default::default() }),
            angle_rad: (0..100).map(|i| (i as f64 * 0.1).sin()).collect(),
            torque_nm: vec![0.5; 100],
            trend_period_ms: 20,
        }
    }

    #[test]
    fn a_frame_shows_every_stage_and_its_figures() {
        let app = App { snapshot: Some(snapshot()), error: None };
        let text = render_to_string(&app, 150, 30);
        for want in [
            "sensor-reader",
            "31337",
            "5001",
            "12.3 / 45.6 / 78.9",
            "11.0 / 50.0 / 99.0",
            "estimator.g2",
            "31338",
            "11 misses observed",
            "2 watchdog trips",
            "generation g2 active; swap: idle",
            "joint angle",
            "motor torque: +0.5000 Nm",
            "4242",
        ] {
            assert!(text.contains(want), "`{want}` missing from\n{text}");
        }
    }

    #[test]
    fn q_quits_and_other_keys_do_not() {
        let mut app = App::default();
        let key = |c| KeyEvent::new(c, KeyModifiers::NONE);
        assert_eq!(app.on_key(key(KeyCode::Char('x'))), Action::Continue);
        assert_eq!(app.on_key(key(KeyCode::Up)), Action::Continue);
        assert_eq!(app.on_key(KeyEvent::new(KeyCode::Char('c'), KeyModifiers::NONE)), Action::Continue);
        assert_eq!(app.on_key(key(KeyCode::Char('q'))), Action::Quit);
        assert_eq!(app.on_key(key(KeyCode::Esc)), Action::Quit);
        assert_eq!(app.on_key(KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL)), Action::Quit);
    }

    #[test]
    fn a_lost_launcher_is_a_message_and_the_last_frame_stays() {
        let mut app = App::default();
        app.update(Ok(snapshot()));
        app.update(Err("the launch ended: cannot connect to /x/control.sock".into()));
        let text = render_to_string(&app, 150, 30);
        assert!(text.contains("the launch ended: cannot connect"), "{text}");
        assert!(text.contains("sensor-reader"), "the last snapshot stays on screen");
        // headless: a failed poll ends the frames with its message
        let mut out = Vec::new();
        let r = run_frames(|| Err("gone".to_string()), 3, Duration::ZERO, (80, 20), &mut out);
        assert_eq!(r, Err("gone".to_string()));
        let before_any = App::default();
        assert!(render_to_string(&before_any, 80, 20).contains("waiting for the launcher"));
    }
}
