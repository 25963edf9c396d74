//! Line and scatter plots as PNG and SVG (plotters), for Fig. 6, the path scenarios' top view,
//! the analysis' step responses and `tradeoff`'s chatter against push recovery.
//!
//! The font (DejaVu Sans Mono, Bitstream Vera licence in `assets/`) is compiled in, so plots
//! render the same on a machine without any fonts installed.
//!
//! A plot directory holds [`MARKER`], the list of the files `epersist` wrote there: a plot
//! replaces only a file that list names (its own earlier plot), never one of the user's
//! (the tables' replace-only-own rule, for files whose format has no room for a marker).

use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
static REGISTER: Once = Once::new();

fn register_font() {
    REGISTER.call_once(|| {
        // The bytes are a valid TrueType file compiled in; failure would mean a corrupt build.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One line (or set of marked points): a label and its points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// `(x, y)` points.
    pub points: Vec<(f64, f64)>,
    /// How the points are drawn.
    pub style: Style,
}

/// How a series is drawn.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum Style {
    /// A line through the points, in order.
    #[default]
    Line,
    /// A dot at each point with the text beside it (one text per point; missing ones blank).
    Points(Vec<String>),
}

/// One panel: axes labels and the lines overlaid on it.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title above the panel.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

/// Widens the narrower of two ranges about its centre to the wider one's span, so a metre is as
/// long across as up (a top view).
fn equal_spans(xs: (f64, f64), ys: (f64, f64)) -> ((f64, f64), (f64, f64)) {
    let span = (xs.1 - xs.0).max(ys.1 - ys.0);
    let widen = |r: (f64, f64)| {
        let c = 0.5 * (r.0 + r.1);
        (c - 0.5 * span, c + 0.5 * span)
    };
    (widen(xs), widen(ys))
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    panels: &[Panel],
    equal_axes: bool,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, panel) in areas.iter().zip(panels) {
        let xs = range(
            panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0)),
        );
        let ys = range(
            panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.1)),
        );
        let (xs, ys) = if equal_axes {
            equal_spans(xs, ys)
        } else {
            (xs, ys)
        };
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc(panel.x_label.as_str())
            .y_desc(panel.y_label.as_str())
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        for (i, s) in panel.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let drawn = match &s.style {
                Style::Line => chart.draw_series(LineSeries::new(
                    s.points.iter().copied(),
                    color.stroke_width(2),
                )),
                Style::Points(texts) => {
                    chart.draw_series(s.points.iter().enumerate().map(|(k, &p)| {
                        let text = texts.get(k).cloned().unwrap_or_default();
                        EmptyElement::at(p)
                            + Circle::new((0, 0), 5, color.filled())
                            + Text::new(text, (8, -6), ("sans-serif", 13).into_font())
                    }))
                }
            };
            let drawn = drawn
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(s.label.as_str());
            match s.style {
                Style::Line => {
                    drawn.legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color))
                }
                Style::Points(_) => drawn.legend(move |(x, y)| {
                    EmptyElement::at((x + 10, y)) + Circle::new((0, 0), 5, color.filled())
                }),
            };
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

/// Writes `dir/name.png` and `dir/name.svg` with `panels` stacked; returns both paths.
pub fn write(dir: &Path, name: &str, panels: &[Panel]) -> anyhow::Result<[PathBuf; 2]> {
    let size = (1000, 380 * panels.len().max(1) as u32);
    write_sized(dir, name, panels, size, false)
}

/// Writes `dir/name.png` and `dir/name.svg` with `panel` square and its axes to one scale (a
/// top view: x and y in the same unit); returns both paths.
pub fn write_top_view(dir: &Path, name: &str, panel: &Panel) -> anyhow::Result<[PathBuf; 2]> {
    write_sized(dir, name, std::slice::from_ref(panel), (790, 800), true)
}

fn write_sized(
    dir: &Path,
    name: &str,
    panels: &[Panel],
    size: (u32, u32),
    equal_axes: bool,
) -> anyhow::Result<[PathBuf; 2]> {
    register_font();
    let files = [format!("{name}.png"), format!("{name}.svg")];
    check_replaceable(dir, &files)?;
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create plot directory {}", dir.display()))?;
    // Listed before they are written: a write cut short leaves a file the next run may replace.
    record(dir, &files)?;
    let [png, svg] = files.map(|f| dir.join(f));
    draw(
        &BitMapBackend::new(&png, size).into_drawing_area(),
        panels,
        equal_axes,
    )
    .with_context(|| format!("writing {}", png.display()))?;
    draw(
        &SVGBackend::new(&svg, size).into_drawing_area(),
        panels,
        equal_axes,
    )
    .with_context(|| format!("writing {}", svg.display()))?;
    Ok([png, svg])
}

/// The file in a plot directory listing, one per line, the files `epersist` wrote there.
pub const MARKER: &str = ".epersist-plots";

/// The files [`MARKER`] in `dir` lists (none when there is no marker).
fn written(dir: &Path) -> anyhow::Result<std::collections::BTreeSet<String>> {
    let marker = dir.join(MARKER);
    if marker.symlink_metadata().is_err() {
        return Ok(Default::default());
    }
    let text = epersist_checkpoint::atomic::read_text(&marker)
        .with_context(|| format!("reading {}", marker.display()))?;
    Ok(text.lines().map(str::to_string).collect())
}

/// Refuses, before any work, to write `names` into the plot directory `dir` where one of them
/// exists and was not written by `epersist` (the marker does not list it), or is no regular
/// file.
pub fn check_replaceable(dir: &Path, names: &[String]) -> anyhow::Result<()> {
    if dir.exists() && !dir.is_dir() {
        anyhow::bail!("--plot {} is not a directory", dir.display());
    }
    let ours = written(dir)?;
    for name in names {
        let p = dir.join(name);
        let Ok(meta) = p.symlink_metadata() else {
            continue;
        };
        if !meta.is_file() || !ours.contains(name) {
            anyhow::bail!(
                "--plot {}: {name} exists and epersist did not write it (its {MARKER} does not list it): remove it or pick another --plot directory",
                dir.display()
            );
        }
    }
    Ok(())
}

/// Adds `names` to the plot directory's list of files `epersist` wrote.
pub fn record(dir: &Path, names: &[String]) -> anyhow::Result<()> {
    let mut all = written(dir)?;
    all.extend(names.iter().cloned());
    let text: String = all.iter().map(|n| format!("{n}\n")).collect();
    epersist_checkpoint::atomic::write_atomic(&dir.join(MARKER), text.as_bytes())
        .with_context(|| format!("writing {}", dir.join(MARKER).display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_top_view_gives_both_axes_the_wider_span_about_their_centres() {
        let (xs, ys) = equal_spans((0.0, 1.0), (-0.25, 0.25));
        assert_eq!(xs, (0.0, 1.0));
        assert_eq!(ys, (-0.5, 0.5));
        assert_eq!(
            equal_spans((2.0, 3.0), (0.0, 4.0)),
            ((0.5, 4.5), (0.0, 4.0))
        );
    }
}
