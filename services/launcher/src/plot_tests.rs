use super::*;

fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("backdrive-plot-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// (width, height) from the IHDR chunk, after checking the PNG signature.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert!(b.len() > 33, "png too short");
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "png magic");
    assert_eq!(&b[12..16], b"IHDR");
    let w = u32::from_be_bytes(b[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(b[20..24].try_into().unwrap());
    (w, h)
}

fn sample_figure() -> Figure {
    let t: Vec<f64> = (0..2000).map(|i| i as f64 * 0.005).collect();
    let reference: Vec<f64> = t.iter().map(|&t| (2.0 * t).sin()).collect();
    let with_comp: Vec<f64> = t.iter().map(|&t| (2.0 * t - 0.05).sin() * 0.98).collect();
    let without: Vec<f64> = t
        .iter()
        .map(|&t| {
            let s = (2.0 * t - 0.3).sin() * 0.85;
            (s * 8.0).round() / 8.0
        })
        .collect();
    let vel: Vec<f64> = (0..60).map(|i| -6.0 + i as f64 * 0.2).collect();
    let volt: Vec<f64> = vel
        .iter()
        .enumerate()
        .map(|(i, &v)| 0.8 * v + 0.3 * v.signum() + ((i * 37 % 11) as f64 - 5.0) * 0.03)
        .collect();
    let (m, c) = linear_fit(&vel, &volt).unwrap();
    let fit_x = vec![-6.0, 6.0];
    let fit_y = fit_x.iter().map(|x| m * x + c).collect();
    let err: Vec<f64> = reference.iter().zip(&without).map(|(a, b)| a - b).collect();
    let err2: Vec<f64> = reference.iter().zip(&with_comp).map(|(a, b)| a - b).collect();
    Figure {
        title: "Friction compensation".into(),
        grid: (2, 2),
        size_px: (1200, 900),
        panels: vec![
            Panel::new(
                "Motor angle",
                "time [s]",
                "angle [rad]",
                vec![
                    Series::dashed("reference", t.clone(), reference.clone()),
                    Series::line("with compensation", t.clone(), with_comp),
                    Series::line("without compensation", t.clone(), without),
                ],
            ),
            Panel::new(
                "Tracking error",
                "time [s]",
                "error [rad]",
                vec![Series::line("without", t.clone(), err), Series::line("with", t.clone(), err2)],
            ),
            Panel::new(
                "Voltage vs. velocity",
                "velocity [rad/s]",
                "voltage [V]",
                vec![Series::points("measured", vel, volt), Series::line(format!("fit: {m:.3} V·s/rad"), fit_x, fit_y)],
            ),
            Panel::new(
                "Small values",
                "time [s]",
                "current [A]",
                vec![Series::line("i", t.clone(), t.iter().map(|t| 2e-4 * (5.0 * t).cos()).collect())],
            ),
        ],
    }
}

#[test]
fn renders_2x2_figure_with_all_styles() {
    let d = tmpdir("2x2");
    let p = d.join("fig.png");
    let out = render_png(&sample_figure(), &p).unwrap();
    assert_eq!(png_size(&p), (1200, 900));
    assert_eq!(out.text_rendered, plot_font().is_some());
    assert_eq!(out.font_path.as_deref(), plot_font());
}

#[test]
fn renders_without_text() {
    let d = tmpdir("notext");
    let p = d.join("fig.png");
    let out = render_png_without_text(&sample_figure(), &p).unwrap();
    assert!(!out.text_rendered);
    assert_eq!(out.font_path, None);
    assert_eq!(png_size(&p), (1200, 900));
}

#[test]
fn degenerate_series_do_not_fail() {
    let d = tmpdir("degenerate");
    let nan = f64::NAN;
    let panels = vec![
        Panel::new("empty", "x", "y", vec![Series::line("empty", vec![], vec![])]),
        Panel::new("no series", "", "", vec![]),
        Panel::new("single", "x", "y", vec![Series::line("one", vec![1.0], vec![2.0])]),
        Panel::new(
            "constant",
            "x",
            "y",
            vec![
                Series::line("c", vec![0.0, 1.0, 2.0], vec![3.0; 3]),
                Series::points("zero", vec![5.0; 4], vec![0.0; 4]),
            ],
        ),
        Panel::new(
            "nan",
            "x",
            "y",
            vec![
                Series::line("gappy", vec![0.0, 1.0, nan, 3.0, 4.0, 5.0], vec![1.0, nan, 2.0, 3.0, f64::INFINITY, 1.0]),
                Series::dashed("all nan", vec![nan; 3], vec![nan; 3]),
                Series::points("mismatched", vec![1.0, 2.0, 3.0], vec![1.0]),
            ],
        ),
        Panel::new(
            "extreme",
            "x",
            "y",
            vec![
                Series::line("big", vec![-1e300, 1e300], vec![1e-300, 2e-300]),
                Series::line("too big", vec![-1e308, 1e308], vec![0.0, 1.0]),
            ],
        ),
    ];
    let fig = Figure {
        title: String::new(),
        panels,
        grid: (2, 2), // too small: extra rows are added
        size_px: (900, 900),
    };
    for (name, text) in [("t.png", true), ("n.png", false)] {
        let p = d.join(name);
        let r = if text { render_png(&fig, &p) } else { render_png_without_text(&fig, &p) };
        r.unwrap();
        assert_eq!(png_size(&p), (900, 900));
    }
    let empty = Figure { title: "nothing".into(), panels: vec![], grid: (0, 0), size_px: (320, 240) };
    let p = d.join("empty.png");
    render_png(&empty, &p).unwrap();
    assert_eq!(png_size(&p), (320, 240));
}

/// 40k-point series render (the PNG is written at its size) and what is drawn is reduced
/// to the pixel grid first: M4 keeps at most first/min/max/last of each pixel column
/// (≤ 4·width points) including the global extremes, and markers keep one per pixel.
/// (The rendering time itself is not asserted: it depends on the host's load.)
#[test]
fn huge_series_are_reduced_to_the_pixel_grid_and_render() {
    let d = tmpdir("huge");
    let n = 40_000;
    let t: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3).collect();
    let y: Vec<f64> = t.iter().map(|t| t.sin() + 0.1 * (t * 300.0).sin()).collect();
    let y2: Vec<f64> = t.iter().map(|t| t.cos()).collect();
    let fig = Figure {
        title: "40k points".into(),
        grid: (1, 3),
        size_px: (1500, 500),
        panels: vec![
            Panel::new("line", "t", "y", vec![Series::line("y", t.clone(), y.clone())]),
            Panel::new("dashed", "t", "y", vec![Series::dashed("y2", t.clone(), y2.clone())]),
            Panel::new("points", "y", "y2", vec![Series::points("phase", y.clone(), y2.clone())]),
        ],
    };
    let p = d.join("huge.png");
    render_png(&fig, &p).unwrap();
    assert_eq!(png_size(&p), (1500, 500));

    // One panel's plotting area is at most 1500/3 × 500 px; take it as 500 × 400.
    let (w, h) = (500usize, 400usize);
    let xr = (0.0, (n - 1) as f64 * 1e-3);
    let yr = (-1.2, 1.2); // |sin t + 0.1 sin 300t| ≤ 1.1
    let run: Vec<(f64, f64)> = t.iter().copied().zip(y.iter().copied()).collect();
    let out = decimate_line(run, xr, yr, w, h);
    assert!(out.len() <= 4 * w, "{} points kept of {n}", out.len());
    let (ymin, ymax) = y.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(out.iter().any(|p| p.1 == ymin) && out.iter().any(|p| p.1 == ymax), "extremes lost");
    assert_eq!(out.first(), Some(&(t[0], y[0])));
    assert_eq!(out.last(), Some(&(t[n - 1], y[n - 1])));

    let pts: Vec<(f64, f64)> = y.iter().copied().zip(y2.iter().copied()).collect();
    let kept = decimate_points(pts, yr, yr, w, h);
    let px = |p: &(f64, f64)| {
        (((p.0 - yr.0) * (w as f64 / 2.4)).floor() as i64, ((p.1 - yr.0) * (h as f64 / 2.4)).floor() as i64)
    };
    let distinct: std::collections::HashSet<_> = kept.iter().map(px).collect();
    assert_eq!(distinct.len(), kept.len(), "two markers in one pixel");
    assert!(kept.len() < n, "no marker dropped");
}

#[test]
fn rejects_bad_size_and_unwritable_path() {
    let mut fig = sample_figure();
    fig.size_px = (0, 100);
    assert!(render_png(&fig, Path::new("/tmp/never.png")).is_err());
    fig.size_px = (200, 100);
    let e = render_png(&fig, Path::new("/nonexistent-dir/x/fig.png")).unwrap_err().to_string();
    assert!(e.contains("fig.png"), "{e}");
}

#[test]
fn decimation_keeps_extremes() {
    let run: Vec<(f64, f64)> = (0..10_000).map(|i| (i as f64, if i == 5_003 { 9.0 } else { 0.0 })).collect();
    let out = decimate_line(run, (0.0, 10_000.0), (-1.0, 10.0), 100, 100);
    assert!(out.len() <= 400, "{}", out.len());
    assert!(out.iter().any(|p| p.1 == 9.0));
    assert_eq!(out.first(), Some(&(0.0, 0.0)));
    assert_eq!(out.last(), Some(&(9_999.0, 0.0)));
}

#[test]
fn ranges_and_ticks() {
    assert_eq!(padded_range(f64::INFINITY, f64::NEG_INFINITY), (0.0, 1.0));
    assert_eq!(padded_range(0.0, 0.0), (-1.0, 1.0));
    let (a, b) = padded_range(3.0, 3.0);
    assert!(a < 3.0 && b > 3.0);
    let (a, b) = padded_range(0.0, 10.0);
    assert!((a + 0.5).abs() < 1e-12 && (b - 10.5).abs() < 1e-12);
    let f = TickFormat::new(&[0.0, 0.25, 0.5], (0.0, 0.5));
    assert_eq!(f.format(0.25, 0.5), "0.25");
    assert_eq!(f.format(0.5, 0.5), "0.50");
    let f = TickFormat::new(&[0.0, 1e-4, 2e-4], (0.0, 2e-4));
    assert_eq!(f.format(1e-4, 2e-4), "1e-4");
    let f = TickFormat::new(&[-1.0, 0.0, 1.0], (-1.0, 1.0));
    assert_eq!(f.format(1e-17, 2.0), "0");
    // y = 2x + 1 through three points: exact up to the SVD's rounding.
    let (m, c) = linear_fit(&[0.0, 1.0, 2.0], &[1.0, 3.0, 5.0]).unwrap();
    assert!((m - 2.0).abs() < 1e-12 && (c - 1.0).abs() < 1e-12, "{m} {c}");
    assert_eq!(linear_fit(&[1.0, 1.0], &[1.0, 2.0]), None);
}
