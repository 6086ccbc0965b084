//! `learner plot`: learning curves from one or more runs' `progress.csv` to PNG, as in the
//! thesis' figures (moving average of 3 over evaluation points; mean ± 1 sample standard
//! deviation over seeds, see [`crate::stats`]).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use plotters::prelude::*;
use plotters::style::register_font;

use crate::stats;

/// One curve: (step, value) points of one run.
type Series = Vec<(f64, f64)>;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

fn register_default_font() -> anyhow::Result<()> {
    for path in FONT_PATHS {
        if let Ok(bytes) = std::fs::read(path) {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| anyhow::anyhow!("bad font {path}"))?;
            return Ok(());
        }
    }
    bail!("no DejaVuSans.ttf found (apt-get install fonts-dejavu-core)")
}

/// Reads column `name` of a `progress.csv`: rows where it is empty are skipped.
pub fn read_column(csv: &Path, name: &str) -> anyhow::Result<Series> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty csv")?.split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == name)
        .with_context(|| format!("no column {name}"))?;
    let mut out = Vec::new();
    for line in lines {
        let cells: Vec<&str> = line.split(',').collect();
        if let (Some(step), Some(v)) = (cells.first(), cells.get(col)) {
            if let (Ok(s), Ok(v)) = (step.parse::<f64>(), v.parse::<f64>()) {
                out.push((s, v));
            }
        }
    }
    Ok(out)
}

/// Trailing moving average over `window` points (the first points average what exists).
pub fn moving_average(series: &Series, window: usize) -> Series {
    (0..series.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(window);
            let slice = &series[lo..=i];
            (
                series[i].0,
                slice.iter().map(|p| p.1).sum::<f64>() / slice.len() as f64,
            )
        })
        .collect()
}

/// (step, mean, standard deviation) points.
pub type Band = Vec<(f64, f64, f64)>;

/// Mean and sample standard deviation (n − 1) across runs at the steps of the shortest run.
pub fn mean_std(runs: &[Series]) -> Band {
    let len = runs.iter().map(|r| r.len()).min().unwrap_or(0);
    (0..len)
        .map(|i| {
            let vals: Vec<f64> = runs.iter().map(|r| r[i].1).collect();
            (runs[0][i].0, stats::mean(&vals), stats::sample_std(&vals))
        })
        .collect()
}

/// Draws one PNG with one line (+ std band) per metric.
fn draw(out: &Path, title: &str, curves: &[(String, Band)]) -> anyhow::Result<()> {
    let root = BitMapBackend::new(out, (900, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let points = curves.iter().flat_map(|(_, c)| c.iter());
    let (mut x1, mut y0, mut y1) = (1.0f64, f64::MAX, f64::MIN);
    for &(x, m, s) in points {
        x1 = x1.max(x);
        y0 = y0.min(m - s);
        y1 = y1.max(m + s);
    }
    if y0 >= y1 {
        (y0, y1) = (y0.min(0.0) - 1.0, y1.max(0.0) + 1.0);
    }
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..x1, y0..y1)?;
    chart.configure_mesh().x_desc("timesteps").draw()?;
    for (i, (name, curve)) in curves.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let band: Vec<(f64, f64)> = curve
            .iter()
            .map(|&(x, m, s)| (x, m + s))
            .chain(curve.iter().rev().map(|&(x, m, s)| (x, m - s)))
            .collect();
        chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.15))))?;
        chart
            .draw_series(LineSeries::new(
                curve.iter().map(|&(x, m, _)| (x, m)),
                color.stroke_width(2),
            ))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// `eval` when the first run logged evaluations, else `rollout`; and that source's reward column.
fn source(csvs: &[PathBuf]) -> (&'static str, &'static str) {
    let has_eval = csvs
        .first()
        .is_some_and(|c| read_column(c, "eval/success_rate").is_ok_and(|s| !s.is_empty()));
    if has_eval {
        ("eval", "eval/mean_reward")
    } else {
        ("rollout", "rollout/ep_rew_mean")
    }
}

/// Column `column` of every csv, smoothed (moving average of 3), as mean ± sample std.
fn curve(csvs: &[PathBuf], column: &str) -> anyhow::Result<Band> {
    let series = csvs
        .iter()
        .map(|c| read_column(c, column).map(|s| moving_average(&s, 3)));
    Ok(mean_std(&series.collect::<anyhow::Result<Vec<_>>>()?))
}

fn progress_csvs(runs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    if runs.is_empty() {
        bail!("no runs given");
    }
    Ok(runs.iter().map(|r| r.join("progress.csv")).collect())
}

/// Renders success rate, mean reward and per-stage rates of `runs` (directories holding
/// `progress.csv`) into `out`. Uses `eval/*` columns when present, else `rollout/*`.
pub fn plot_runs(runs: &[PathBuf], out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let csvs = progress_csvs(runs)?;
    register_default_font()?;
    std::fs::create_dir_all(out)?;
    let (prefix, reward) = source(&csvs);
    let figures: [(&str, &str, Vec<String>); 3] = [
        (
            "success_rate.png",
            "Success rate",
            vec![format!("{prefix}/success_rate")],
        ),
        (
            "mean_reward.png",
            "Mean episode reward",
            vec![reward.to_string()],
        ),
        (
            "stage_rates.png",
            "Stage rates",
            ["reach", "touch", "grasp", "lift"]
                .iter()
                .map(|s| format!("{prefix}/{s}_rate"))
                .collect(),
        ),
    ];
    let mut written = Vec::new();
    for (file, title, columns) in figures {
        let curves = columns
            .iter()
            .map(|c| Ok((c.clone(), curve(&csvs, c)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let path = out.join(file);
        draw(
            &path,
            &format!("{title} ({} run(s), moving average 3)", runs.len()),
            &curves,
        )?;
        written.push(path);
    }
    Ok(written)
}

/// Compares groups of runs (e.g. the seeds of each config): `success_rate.png` and
/// `mean_reward.png` in `out` with one mean ± sample std curve per group, named by the group.
/// All groups use the first group's source (`eval/*` when it logged evaluations).
pub fn plot_groups(groups: &[(String, Vec<PathBuf>)], out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let csvs = groups
        .iter()
        .map(|(name, runs)| Ok((name, progress_csvs(runs)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let Some((_, first)) = csvs.first() else {
        bail!("no groups given")
    };
    register_default_font()?;
    std::fs::create_dir_all(out)?;
    let (prefix, reward) = source(first);
    let success = format!("{prefix}/success_rate");
    let mut written = Vec::new();
    for (file, title, column) in [
        ("success_rate.png", "Success rate", success.as_str()),
        ("mean_reward.png", "Mean episode reward", reward),
    ] {
        let curves = csvs
            .iter()
            .map(|(name, c)| Ok((name.to_string(), curve(c, column)?)))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let path = out.join(file);
        draw(
            &path,
            &format!("{title} ({column}; mean ± std over seeds, moving average 3)"),
            &curves,
        )?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_of_three() {
        let s = vec![(1.0, 3.0), (2.0, 6.0), (3.0, 9.0), (4.0, 0.0)];
        assert_eq!(
            moving_average(&s, 3),
            vec![(1.0, 3.0), (2.0, 4.5), (3.0, 6.0), (4.0, 5.0)]
        );
    }

    #[test]
    fn mean_and_std_across_runs() {
        let a = vec![(1.0, 1.0), (2.0, 2.0)];
        let b = vec![(1.0, 3.0), (2.0, 2.0), (3.0, 7.0)];
        // Sample std of [1, 3]: √((1 + 1) / 1) = √2.
        assert_eq!(
            mean_std(&[a, b]),
            vec![(1.0, 2.0, 2f64.sqrt()), (2.0, 2.0, 0.0)]
        );
    }
}
