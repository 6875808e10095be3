//! PNG line charts for the experiment report: one line per series with an optional shaded band
//! (mean ± spread), a legend, axis labels, tick numbers and a title.
//!
//! Text is drawn with DejaVu Sans compiled into the binary (from the `dejavu` crate) through
//! plotters' `ab_glyph` renderer, so nothing is read from the system's font folders and nothing is
//! downloaded; the picture is encoded with the `png` crate. (plotters must not be built with its
//! `ttf` feature anywhere in the workspace: that feature replaces the embedded fonts by system
//! font lookup.)
use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::files::write_atomic;

/// One line of a chart.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// The legend's name for the line.
    pub name: String,
    /// The x of each point.
    pub x: Vec<f64>,
    /// The y of each point (a mean over runs).
    pub mean: Vec<f64>,
    /// The standard deviation at each point, drawn as a shaded band mean ± spread.
    pub spread: Option<Vec<f64>>,
}

/// A line chart.
#[derive(Clone, Debug, PartialEq)]
pub struct Chart {
    /// The title above the plot.
    pub title: String,
    /// The x axis' label.
    pub x_label: String,
    /// The y axis' label.
    pub y_label: String,
    /// The lines, drawn in order, each in its own colour.
    pub series: Vec<Series>,
    /// The y range to show; `None` fits the data (bands included).
    pub y_range: Option<(f64, f64)>,
}

/// The smallest picture `write_png` draws (width, height).
pub const MIN_SIZE: (u32, u32) = (200, 150);
/// The largest picture side `write_png` draws.
pub const MAX_SIDE: u32 = 8192;

/// Line colours (Tableau 10), used in order and repeated past ten series.
pub const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

/// The font family name the embedded font is registered under.
const FONT: &str = "sans-serif";

/// Checks `chart` and draws it into a PNG of `width` x `height` pixels at `path`, atomically (a
/// temporary file in the same folder, then a rename: see [`write_atomic`]).
///
/// Rejects with [`Error::InvalidInput`] a chart without series, a series without points or whose
/// `x`, `mean` and `spread` lengths differ, non-finite numbers, a negative spread, an empty or
/// reversed `y_range` and a size outside [`MIN_SIZE`]..=[`MAX_SIDE`].
pub fn write_png(chart: &Chart, path: &Path, width: u32, height: u32) -> Result<()> {
    validate(chart, width, height)?;
    if path.file_name().is_none() {
        return Err(invalid("path", format!("{} has no file name", path.display())));
    }
    let mut pixels = vec![255u8; width as usize * height as usize * 3];
    {
        let area = BitMapBackend::with_buffer(&mut pixels, (width, height)).into_drawing_area();
        draw(chart, &area).map_err(|e| Error::io(path, std::io::Error::other(format!("drawing the chart: {e}"))))?;
        area.present().map_err(|e| Error::io(path, std::io::Error::other(format!("drawing the chart: {e}"))))?;
    }
    let bytes = encode_png(&pixels, width, height).map_err(|e| Error::io(path, std::io::Error::other(e)))?;
    write_atomic(path, &bytes)
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Error {
    Error::InvalidInput { field: field.into(), reason: reason.into() }
}

fn validate(chart: &Chart, width: u32, height: u32) -> Result<()> {
    if !(MIN_SIZE.0..=MAX_SIDE).contains(&width) || !(MIN_SIZE.1..=MAX_SIDE).contains(&height) {
        return Err(invalid(
            "size",
            format!("{width}x{height} is outside {}x{}..={MAX_SIDE}x{MAX_SIDE}", MIN_SIZE.0, MIN_SIZE.1),
        ));
    }
    if chart.series.is_empty() {
        return Err(invalid("series", "the chart has no series"));
    }
    for (i, s) in chart.series.iter().enumerate() {
        let field = |f: &str| format!("series[{i}].{f}");
        if s.x.is_empty() {
            return Err(invalid(field("x"), format!("series `{}` has no points", s.name)));
        }
        if s.mean.len() != s.x.len() {
            return Err(invalid(
                field("mean"),
                format!("series `{}`: {} means for {} x values", s.name, s.mean.len(), s.x.len()),
            ));
        }
        if let Some(spread) = &s.spread {
            if spread.len() != s.x.len() {
                return Err(invalid(
                    field("spread"),
                    format!("series `{}`: {} spreads for {} x values", s.name, spread.len(), s.x.len()),
                ));
            }
            if let Some(v) = spread.iter().find(|v| !v.is_finite() || **v < 0.0) {
                return Err(invalid(
                    field("spread"),
                    format!("series `{}`: spread {v} is not finite and >= 0", s.name),
                ));
            }
        }
        for (f, values) in [("x", &s.x), ("mean", &s.mean)] {
            if let Some(v) = values.iter().find(|v| !v.is_finite()) {
                return Err(invalid(field(f), format!("series `{}`: {v} is not finite", s.name)));
            }
        }
    }
    if let Some((lo, hi)) = chart.y_range
        && !(lo.is_finite() && hi.is_finite() && lo < hi)
    {
        return Err(invalid("y_range", format!("({lo}, {hi}) is not a finite range with low < high")));
    }
    Ok(())
}

/// Registers the embedded fonts once; false if they could not be parsed (never expected).
fn fonts_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
            && plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold()).is_ok()
    })
}

fn colour(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// A range with some room around the data; a single value gets a unit-wide range.
fn padded(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    if hi - lo <= f64::EPSILON * lo.abs().max(hi.abs()).max(1.0) {
        (lo - 0.5, hi + 0.5)
    } else {
        let d = (hi - lo) * pad;
        (lo - d, hi + d)
    }
}

fn data_ranges(chart: &Chart) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in &chart.series {
        for (i, (&x, &m)) in s.x.iter().zip(&s.mean).enumerate() {
            let d = s.spread.as_ref().map_or(0.0, |sp| sp[i]);
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(m - d);
            y1 = y1.max(m + d);
        }
    }
    let x = if x1 > x0 { (x0, x1) } else { padded(x0, x1, 0.0) };
    let y = chart.y_range.unwrap_or_else(|| padded(y0, y1, 0.05));
    (x, y)
}

/// Tick numbers without float noise: as many decimals as the tick step needs, and a `k` or `M`
/// suffix on an axis that reaches 10 000 or 10 000 000.
fn tick_label(v: f64, range: (f64, f64)) -> String {
    let reach = range.0.abs().max(range.1.abs());
    let (div, suffix) = if reach >= 1e7 {
        (1e6, "M")
    } else if reach >= 1e4 {
        (1e3, "k")
    } else {
        (1.0, "")
    };
    let step = (range.1 - range.0) / div / 10.0;
    let decimals = if step > 0.0 { (-step.log10().floor()).clamp(0.0, 8.0) as usize } else { 2 };
    let v = v / div;
    let s = if v == 0.0 { format!("{:.decimals$}", 0.0) } else { format!("{v:.decimals$}") };
    // A tiny negative number rounds to "-0.0"; show it as zero.
    let s = if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') { s[1..].to_string() } else { s };
    if s.chars().all(|c| c == '0' || c == '.') { s } else { s + suffix }
}

/// Where the legend covers the least data: the corner of the emptier vertical half on the right.
fn legend_position(chart: &Chart, x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let mid = (x.0 + x.1) / 2.0;
    let ymid = (y.0 + y.1) / 2.0;
    let (mut high, mut low) = (0usize, 0usize);
    for s in &chart.series {
        for (&px, &py) in s.x.iter().zip(&s.mean) {
            if px >= mid {
                if py >= ymid {
                    high += 1;
                } else {
                    low += 1;
                }
            }
        }
    }
    if high > low { SeriesLabelPosition::LowerRight } else { SeriesLabelPosition::UpperRight }
}

type DrawResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn draw(chart: &Chart, area: &DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult<()> {
    if !fonts_ready() {
        return Err("the embedded font could not be loaded".into());
    }
    let (w, h) = area.dim_in_pixel();
    let unit = f64::from(w.min(h * 4 / 3)) / 600.0;
    let px = |v: f64| (v * unit).round().max(1.0);
    let title_size = px(24.0);
    let label_size = px(17.0);
    let tick_size = px(14.0);
    area.fill(&WHITE)?;
    let ((x0, x1), (y0, y1)) = data_ranges(chart);
    let mut ctx = ChartBuilder::on(area)
        .caption(&chart.title, (FONT, title_size).into_font().style(FontStyle::Bold))
        .margin(px(14.0) as u32)
        .margin_right(px(30.0) as u32)
        .x_label_area_size(px(48.0) as u32)
        .y_label_area_size(px(68.0) as u32)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    let x_fmt = |v: &f64| tick_label(*v, (x0, x1));
    let y_fmt = |v: &f64| tick_label(*v, (y0, y1));
    ctx.configure_mesh()
        .x_desc(&chart.x_label)
        .y_desc(&chart.y_label)
        .axis_desc_style((FONT, label_size))
        .label_style((FONT, tick_size))
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .x_labels(8)
        .y_labels(8)
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(210, 210, 210))
        .draw()?;
    let stroke = px(2.5) as u32;
    // Bands first, so that every line stays visible on top of every band.
    for (i, s) in chart.series.iter().enumerate() {
        if let Some(spread) = &s.spread {
            let upper = s.x.iter().zip(&s.mean).zip(spread).map(|((&x, &m), &d)| (x, (m + d).clamp(y0, y1)));
            let lower = s.x.iter().zip(&s.mean).zip(spread).rev().map(|((&x, &m), &d)| (x, (m - d).clamp(y0, y1)));
            let band: Vec<(f64, f64)> = upper.chain(lower).collect();
            ctx.draw_series(std::iter::once(Polygon::new(band, colour(i).mix(0.18).filled())))?;
        }
    }
    for (i, s) in chart.series.iter().enumerate() {
        let c = colour(i);
        let points: Vec<(f64, f64)> = s.x.iter().zip(&s.mean).map(|(&x, &m)| (x, m)).collect();
        if points.len() == 1 {
            ctx.draw_series(std::iter::once(Circle::new(points[0], stroke * 2, c.filled())))?;
        }
        ctx.draw_series(LineSeries::new(points, c.stroke_width(stroke)))?
            .label(s.name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(stroke)));
    }
    ctx.configure_series_labels()
        .position(legend_position(chart, (x0, x1), (y0, y1)))
        .label_font((FONT, tick_size))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .margin(px(10.0) as u32)
        .draw()?;
    Ok(())
}

/// A fresh hidden name beside `path` for the temporary file.
fn encode_png(rgb: &[u8], width: u32, height: u32) -> std::result::Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve(name: &str, f: impl Fn(f64) -> f64, spread: bool) -> Series {
        let x: Vec<f64> = (0..=50).map(|i| i as f64 * 2000.0).collect();
        let mean: Vec<f64> = x.iter().map(|&x| f(x / 100_000.0)).collect();
        let spread = spread.then(|| x.iter().map(|&x| 0.4 + 1.2 * (x / 100_000.0)).collect());
        Series { name: name.into(), x, mean, spread }
    }

    fn demo_chart() -> Chart {
        Chart {
            title: "FetchTheKey, 3 keys: return over 10 runs".into(),
            x_label: "environment steps".into(),
            y_label: "episode return (mean ± std)".into(),
            series: vec![
                curve("PRR (ours)", |t| 10.0 * (1.0 - (-4.0 * t).exp()), true),
                curve("PPO from scratch", |t| 6.0 * t * t, true),
                curve("Fine-tuned baseline", |t| 8.0 * t.sqrt(), false),
            ],
            y_range: Some((-1.0, 11.0)),
        }
    }

    fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    fn count_colour(rgb: &[u8], c: (u8, u8, u8)) -> usize {
        rgb.chunks_exact(3).filter(|p| (p[0], p[1], p[2]) == c).count()
    }

    #[test]
    fn writes_a_png_of_the_requested_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        let mut chart = demo_chart();
        chart.series.truncate(2);
        chart.y_range = None;
        write_png(&chart, &path, 640, 420).unwrap();
        assert!(path.exists());
        let (w, h, rgb) = read_png(&path);
        assert_eq!((w, h), (640, 420));
        // Both lines are drawn in their own colours.
        for (i, &c) in PALETTE.iter().enumerate().take(2) {
            assert!(count_colour(&rgb, c) > 200, "series {i} colour missing");
        }
        // Text is there: dark pixels well outside the plot lines' colours.
        let dark = rgb.chunks_exact(3).filter(|p| p.iter().all(|&c| c < 60)).count();
        assert!(dark > 500, "only {dark} dark pixels: no text?");
        // No temporary file is left behind, and overwriting works.
        write_png(&chart, &path, 300, 200).unwrap();
        assert_eq!(read_png(&path).0, 300);
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, vec![std::ffi::OsString::from("curves.png")]);
    }

    #[test]
    fn single_points_and_flat_lines_are_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.png");
        let chart = Chart {
            title: "flat".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series: vec![
                Series { name: "one point".into(), x: vec![3.0], mean: vec![1.0], spread: Some(vec![0.0]) },
                Series { name: "flat".into(), x: vec![0.0, 1.0], mean: vec![1.0, 1.0], spread: None },
            ],
            y_range: None,
        };
        write_png(&chart, &path, 400, 300).unwrap();
        assert_eq!(read_png(&path).0, 400);
    }

    #[test]
    fn bad_input_is_invalid_input() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        let expect_invalid = |chart: &Chart, w: u32, h: u32, field: &str| match write_png(chart, &path, w, h) {
            Err(Error::InvalidInput { field: f, .. }) => assert_eq!(f, field),
            other => panic!("expected InvalidInput on {field}, got {other:?}"),
        };
        let good = demo_chart();
        let mut c = good.clone();
        c.series[1].mean.pop();
        expect_invalid(&c, 640, 480, "series[1].mean");
        let empty = Chart { series: vec![], ..good.clone() };
        expect_invalid(&empty, 640, 480, "series");
        let mut c = good.clone();
        c.series[0].x.clear();
        c.series[0].mean.clear();
        c.series[0].spread = None;
        expect_invalid(&c, 640, 480, "series[0].x");
        let mut c = good.clone();
        c.series[0].spread.as_mut().unwrap().push(1.0);
        expect_invalid(&c, 640, 480, "series[0].spread");
        let mut c = good.clone();
        c.series[0].spread.as_mut().unwrap()[3] = -1.0;
        expect_invalid(&c, 640, 480, "series[0].spread");
        let mut c = good.clone();
        c.series[2].mean[5] = f64::NAN;
        expect_invalid(&c, 640, 480, "series[2].mean");
        let c = Chart { y_range: Some((1.0, 1.0)), ..good.clone() };
        expect_invalid(&c, 640, 480, "y_range");
        expect_invalid(&good, 10, 480, "size");
        expect_invalid(&good, 640, 100_000, "size");
        assert!(!path.exists());
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none(), "nothing written");
    }

    #[test]
    fn tick_labels_are_clean() {
        assert_eq!(tick_label(0.30000000000000004, (0.0, 1.0)), "0.3");
        assert_eq!(tick_label(0.25, (0.0, 0.5)), "0.25");
        assert_eq!(tick_label(40000.0, (0.0, 100_000.0)), "40k");
        assert_eq!(tick_label(2000.0, (0.0, 10_000.0)), "2k");
        assert_eq!(tick_label(12500.0, (10_000.0, 15_000.0)), "12.5k");
        assert_eq!(tick_label(0.0, (0.0, 100_000.0)), "0");
        assert_eq!(tick_label(1.5e7, (0.0, 3e7)), "15M");
        assert_eq!(tick_label(900.0, (0.0, 1000.0)), "900");
        assert_eq!(tick_label(2.0, (-1.0, 11.0)), "2");
        assert_eq!(tick_label(-1e-17, (-1.0, 1.0)), "0.0");
        assert_eq!(tick_label(-0.001, (-1.0, 1.0)), "0.0");
    }

    /// The demo chart of three curves, two with a spread band, and a legend: the PNG decodes at
    /// the requested size, every series is drawn in its colour, most of the picture is
    /// background, and bands and anti-aliased text give it more than a few colours. Set
    /// `PRR_PLOT_DEMO` to a path to keep a copy to look at.
    #[test]
    fn demo_png() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demo.png");
        write_png(&demo_chart(), &path, 900, 560).unwrap();
        let (w, h, rgb) = read_png(&path);
        assert_eq!((w, h), (900, 560));
        assert_eq!(rgb.len(), 900 * 560 * 3);
        for (i, &c) in PALETTE.iter().enumerate().take(3) {
            assert!(count_colour(&rgb, c) > 200, "series {i} colour missing");
        }
        let white = count_colour(&rgb, (255, 255, 255));
        assert!(white > rgb.len() / 3 / 2, "only {white} background pixels");
        let distinct: std::collections::HashSet<&[u8]> = rgb.chunks_exact(3).collect();
        assert!(distinct.len() > 20, "{} colours: the bands and anti-aliased text are missing", distinct.len());
        if let Some(keep) = std::env::var_os("PRR_PLOT_DEMO") {
            std::fs::copy(&path, keep).unwrap();
        }
    }
}
