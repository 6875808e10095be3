//! `prrd plot`: a PNG line chart from a CSV of series (the engine's `plot` module), for reports
//! made outside the daemon, e.g. `games/duel/report.py`.
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;

use prr_engine::plot::{Chart, Series, write_png};

/// Arguments of `prrd plot`.
#[derive(Debug, Args)]
pub struct PlotArgs {
    /// The points: a CSV with the header `series,x,mean,spread`, one point a line, the series in
    /// the order they first appear; `spread` (a standard deviation, drawn as a band) may be
    /// empty, and must then be empty on every line of its series.
    #[arg(long)]
    pub csv: PathBuf,
    /// The PNG to write (atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// The chart's title.
    #[arg(long, default_value = "")]
    pub title: String,
    /// The x axis' label.
    #[arg(long, default_value = "")]
    pub x_label: String,
    /// The y axis' label.
    #[arg(long, default_value = "")]
    pub y_label: String,
    /// The y range to show, as MIN,MAX (default: fit the data).
    #[arg(long, value_name = "MIN,MAX")]
    pub y_range: Option<String>,
    /// The picture's width in pixels.
    #[arg(long, default_value_t = 900)]
    pub width: u32,
    /// The picture's height in pixels.
    #[arg(long, default_value_t = 540)]
    pub height: u32,
}

/// `prrd plot`.
pub fn run(a: PlotArgs) -> anyhow::Result<i32> {
    let text = std::fs::read_to_string(&a.csv).with_context(|| format!("--csv {}", a.csv.display()))?;
    let series = parse_series(&text).with_context(|| format!("--csv {}", a.csv.display()))?;
    let y_range = a.y_range.as_deref().map(parse_range).transpose().context("--y-range")?;
    let chart = Chart { title: a.title, x_label: a.x_label, y_label: a.y_label, series, y_range };
    write_png(&chart, &a.out, a.width, a.height)?;
    println!("wrote {}", a.out.display());
    Ok(0)
}

fn parse_range(text: &str) -> anyhow::Result<(f64, f64)> {
    let (lo, hi) = text.split_once(',').with_context(|| format!("`{text}`: expected MIN,MAX"))?;
    Ok((number(lo, "MIN")?, number(hi, "MAX")?))
}

fn number(text: &str, what: &str) -> anyhow::Result<f64> {
    text.trim().parse::<f64>().with_context(|| format!("{what} `{text}` is not a number"))
}

/// The series of a `series,x,mean,spread` CSV, in the order they first appear.
pub fn parse_series(text: &str) -> anyhow::Result<Vec<Series>> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, header)) if header.trim() == "series,x,mean,spread" => {}
        _ => bail!("line 1: expected the header `series,x,mean,spread`"),
    }
    let mut series: Vec<Series> = Vec::new();
    for (k, line) in lines {
        let at = || format!("line {}", k + 1);
        let fields: Vec<&str> = line.split(',').collect();
        let [name, x, mean, spread] = fields[..] else {
            bail!("{}: expected 4 fields, found {}", at(), fields.len());
        };
        let index = match series.iter().position(|s| s.name == name) {
            Some(i) => i,
            None => {
                let spread = (!spread.trim().is_empty()).then(Vec::new);
                series.push(Series { name: name.to_string(), x: vec![], mean: vec![], spread });
                series.len() - 1
            }
        };
        let s = &mut series[index];
        s.x.push(number(x, "x").with_context(at)?);
        s.mean.push(number(mean, "mean").with_context(at)?);
        match (&mut s.spread, spread.trim().is_empty()) {
            (Some(v), false) => v.push(number(spread, "spread").with_context(at)?),
            (None, true) => {}
            _ => bail!("{}: series `{name}` has a spread on some lines only", at()),
        }
    }
    if series.is_empty() {
        bail!("no points after the header");
    }
    Ok(series)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_keep_their_order_and_bands() {
        let s = parse_series("series,x,mean,spread\nprr,0,1.5,0.5\nppo,0,-2,\nprr,100,3,0.25\n").unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].name.as_str(), s[0].x.clone(), s[0].mean.clone()), ("prr", vec![0.0, 100.0], vec![1.5, 3.0]));
        assert_eq!(s[0].spread, Some(vec![0.5, 0.25]));
        assert_eq!((s[1].name.as_str(), s[1].spread.clone()), ("ppo", None));
    }

    fn args(csv: PathBuf, out: PathBuf) -> PlotArgs {
        let (title, x_label, y_label) = ("t".to_string(), "x".to_string(), "y".to_string());
        PlotArgs { csv, out, title, x_label, y_label, y_range: Some("-1,2".into()), width: 300, height: 200 }
    }

    #[test]
    fn writes_a_png_and_refuses_a_bad_range_without_a_file() {
        let dir = std::env::temp_dir().join(format!("prrd-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("points.csv");
        std::fs::write(&csv, "series,x,mean,spread\na,0,0,0.1\na,1,1,0.2\nb,0,1,\nb,1,0,\n").unwrap();
        let png = dir.join("chart.png");
        assert_eq!(run(args(csv.clone(), png.clone())).unwrap(), 0);
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        // A reversed range is refused by the engine's checks, and nothing is written.
        let other = dir.join("other.png");
        let mut bad = args(csv, other.clone());
        bad.y_range = Some("2,-1".into());
        assert!(run(bad).is_err());
        assert!(!other.exists());
        let mut bad = args(dir.join("points.csv"), other.clone());
        bad.y_range = Some("2".into());
        assert!(format!("{:#}", run(bad).unwrap_err()).contains("expected MIN,MAX"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_csv_is_refused_with_the_line() {
        let err = |text: &str| format!("{:#}", parse_series(text).unwrap_err());
        assert!(err("x,y\n1,2\n").contains("line 1: expected the header"));
        assert!(err("series,x,mean,spread\nprr,0,1\n").contains("line 2: expected 4 fields, found 3"));
        assert!(err("series,x,mean,spread\nprr,0,one,\n").contains("line 2: mean `one` is not a number"));
        assert!(err("series,x,mean,spread\nprr,0,1,0.1\nprr,1,1,\n").contains("line 3: series `prr` has a spread"));
        assert!(err("series,x,mean,spread\n").contains("no points"));
    }
}
