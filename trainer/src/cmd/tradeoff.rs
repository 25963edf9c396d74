//! `epersist tradeoff CHATTER.csv PUSHES.csv …`: each controller's motor chatter against its
//! push recovery, as a table and a scatter plot.
//!
//! A controller can be smooth by being weak: the shipped PID cascade chatters least and falls
//! under 0.08 N·s pushes. Both axes together show which smoothness was paid for with
//! disturbance rejection. Each pair of tables is one `eval --episodes-csv` of the same
//! controllers on a scenario without pushes (`tilt10`: the chatter, |Δduty| and reversals per
//! second) and one on a push scenario (`push`, `push08`: the fraction of episodes upright). Pairs
//! from different evaluations (different loops, control files) are overlaid, each its own colour.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;

use epersist_evaluation::episode_table::{self, EpisodeTable};
use epersist_evaluation::episodes::EvalSummary;
use epersist_evaluation::metrics::MetricsSummary;

use crate::plot::{self, Panel, Series, Style};

/// Arguments of `epersist tradeoff`.
#[derive(Debug, Clone, Args)]
pub struct TradeoffArgs {
    /// `eval --episodes-csv` tables in pairs: the chatter table (a scenario without pushes, e.g.
    /// `tilt10`), then the push table (`push` or `push08`) of the same controllers.
    #[arg(required = true, num_args = 2..)]
    pub tables: Vec<PathBuf>,
    /// A name for each pair, in order (the legend; default: the chatter table's file name).
    #[arg(long)]
    pub label: Vec<String>,
    /// Write tradeoff.png and tradeoff.svg into this directory.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
}

/// One controller of one pair.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TradeoffPoint {
    /// The pair's label.
    pub label: String,
    /// The controller, as `eval` named it.
    pub controller: String,
    /// Mean |Δ signed duty| per decision on the chatter table's episodes.
    pub duty_smoothness: f64,
    /// Mean reversals of the signed duty per second on the same episodes.
    pub reversals_per_s: f64,
    /// Fraction of the chatter table's episodes upright to the end.
    pub upright_rate: f64,
    /// Fraction of the push table's episodes upright to the end.
    pub push_recovery_rate: f64,
}

/// What `tradeoff` found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TradeoffReport {
    /// Every controller of every pair, in the tables' order.
    pub points: Vec<TradeoffPoint>,
    /// The plot files written.
    pub plots: Vec<PathBuf>,
}

/// Whether a scenario (as an episode table writes it) disturbs its episodes with a push.
fn is_push(scenario: &str) -> bool {
    scenario == "push" || scenario == "push08"
}

/// The points of one pair: every controller of the chatter table, found by name in the push
/// table.
pub fn pair_points(
    label: &str,
    chatter: &EpisodeTable,
    pushes: &EpisodeTable,
) -> anyhow::Result<Vec<TradeoffPoint>> {
    if is_push(&chatter.scenario) {
        bail!(
            "the first table of a pair measures chatter, on a scenario without pushes; this one is `{}`",
            chatter.scenario
        );
    }
    if !is_push(&pushes.scenario) {
        bail!(
            "the second table of a pair measures push recovery (`push` or `push08`); this one is `{}`",
            pushes.scenario
        );
    }
    if chatter.controllers.is_empty() {
        bail!("the chatter table has no controllers");
    }
    chatter
        .controllers
        .iter()
        .map(|c| {
            let p = pushes
                .controllers
                .iter()
                .find(|p| p.name == c.name)
                .with_context(|| format!("controller `{}` is not in the push table", c.name))?;
            let metrics: Vec<_> = c.episodes.iter().map(|e| e.metrics).collect();
            let m = MetricsSummary::of(&metrics);
            Ok(TradeoffPoint {
                label: label.to_string(),
                controller: c.name.clone(),
                duty_smoothness: m.duty_smoothness,
                reversals_per_s: m.reversals_per_s,
                upright_rate: EvalSummary::of(&c.episodes).success_rate,
                push_recovery_rate: EvalSummary::of(&p.episodes).success_rate,
            })
        })
        .collect()
}

/// A short name for a plot's point: a checkpoint's folder and file stem, else the name.
fn short_name(controller: &str) -> String {
    let p = Path::new(controller);
    match (p.extension().and_then(|e| e.to_str()), p.file_stem()) {
        (Some("safetensors"), Some(stem)) => {
            let dir = p
                .parent()
                .and_then(Path::file_name)
                .map(|d| format!("{}/", d.to_string_lossy()))
                .unwrap_or_default();
            format!("{dir}{}", stem.to_string_lossy())
        }
        _ => controller.to_string(),
    }
}

/// The scatter: |Δduty| across, push recovery up, one colour per pair.
pub fn panel(points: &[TradeoffPoint]) -> Panel {
    let mut labels: Vec<&str> = Vec::new();
    for p in points {
        if !labels.contains(&p.label.as_str()) {
            labels.push(&p.label);
        }
    }
    Panel {
        title: "motor chatter against push recovery".into(),
        x_label: "|Δduty| per decision (no pushes)".into(),
        y_label: "upright after pushes (%)".into(),
        series: labels
            .iter()
            .map(|l| {
                let mine: Vec<&TradeoffPoint> = points.iter().filter(|p| p.label == *l).collect();
                Series {
                    label: l.to_string(),
                    points: mine
                        .iter()
                        .map(|p| (p.duty_smoothness, 100.0 * p.push_recovery_rate))
                        .collect(),
                    style: Style::Points(mine.iter().map(|p| short_name(&p.controller)).collect()),
                }
            })
            .collect(),
    }
}

/// Runs `epersist tradeoff`.
pub fn tradeoff(args: &TradeoffArgs) -> anyhow::Result<TradeoffReport> {
    if !args.tables.len().is_multiple_of(2) {
        bail!(
            "{} tables given: they come in pairs, a chatter table then a push table",
            args.tables.len()
        );
    }
    let pairs = args.tables.len() / 2;
    if !args.label.is_empty() && args.label.len() != pairs {
        bail!(
            "{} --label for {pairs} pairs of tables: give one per pair, or none",
            args.label.len()
        );
    }
    let names: BTreeSet<&String> = args.label.iter().collect();
    if names.len() != args.label.len() {
        bail!("two pairs have the same --label: the legend could not tell them apart");
    }
    if let Some(dir) = &args.plot {
        plot::check_replaceable(dir, &["tradeoff.png".into(), "tradeoff.svg".into()])?;
    }
    let mut points = Vec::new();
    for (k, pair) in args.tables.chunks(2).enumerate() {
        let label = match args.label.get(k) {
            Some(l) => l.clone(),
            None => pair[0].file_name().map_or_else(
                || pair[0].display().to_string(),
                |f| f.to_string_lossy().into(),
            ),
        };
        let chatter = episode_table::read(&pair[0])?;
        let pushes = episode_table::read(&pair[1])?;
        points.extend(
            pair_points(&label, &chatter, &pushes)
                .with_context(|| format!("{} and {}", pair[0].display(), pair[1].display()))?,
        );
    }
    print_table(&points);
    let plots = match &args.plot {
        Some(dir) => {
            let files = plot::write(dir, "tradeoff", &[panel(&points)])?;
            for f in &files {
                println!("wrote {}", f.display());
            }
            files.to_vec()
        }
        None => Vec::new(),
    };
    let report = TradeoffReport { points, plots };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}

fn print_table(points: &[TradeoffPoint]) {
    let width = points
        .iter()
        .map(|p| p.label.chars().count() + p.controller.chars().count() + 3)
        .max()
        .unwrap_or(10)
        .max(10);
    println!(
        "{:<width$}  {:>8}  {:>6}  {:>8}  {:>8}",
        "controller", "|Δduty|", "rev/s", "upright", "pushes"
    );
    for p in points {
        println!(
            "{:<width$}  {:>8.4}  {:>6.2}  {:>7.1}%  {:>7.1}%",
            format!("{} · {}", p.label, p.controller),
            p.duty_smoothness,
            p.reversals_per_s,
            100.0 * p.upright_rate,
            100.0 * p.push_recovery_rate
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use epersist_evaluation::episode_table::ControllerEpisodes;
    use epersist_evaluation::episodes::EpisodeResult;
    use epersist_evaluation::metrics::EpisodeMetrics;

    fn episode(seed: u64, fell: bool, duty: f64) -> EpisodeResult {
        EpisodeResult {
            seed,
            ret: 1.0,
            len: 100,
            terminated: fell,
            drift_m: 0.0,
            metrics: EpisodeMetrics {
                duty_smoothness: duty,
                reversals_per_s: 10.0 * duty,
                ..EpisodeMetrics::EMPTY
            },
            path: None,
            metrics_seconds: 1.0,
            trace: None,
        }
    }

    fn table(scenario: &str, rows: &[(&str, &[(bool, f64)])]) -> EpisodeTable {
        EpisodeTable {
            scenario: scenario.into(),
            controllers: rows
                .iter()
                .map(|(name, eps)| ControllerEpisodes {
                    name: name.to_string(),
                    episodes: eps
                        .iter()
                        .enumerate()
                        .map(|(k, &(fell, duty))| episode(k as u64, fell, duty))
                        .collect(),
                })
                .collect(),
        }
    }

    #[test]
    fn each_controller_pairs_its_chatter_with_its_push_recovery() {
        let chatter = table(
            "tilt10",
            &[
                ("lqr", &[(false, 0.1), (false, 0.3)]),
                ("pid", &[(false, 0.02), (true, 0.04)]),
            ],
        );
        let pushes = table(
            "push08",
            &[
                (
                    "pid",
                    &[(true, 0.0), (false, 0.0), (true, 0.0), (true, 0.0)],
                ),
                ("lqr", &[(false, 0.0), (false, 0.0)]),
            ],
        );
        let pts = pair_points("today", &chatter, &pushes).unwrap();
        assert_eq!(pts.len(), 2);
        assert_eq!(pts[0].controller, "lqr");
        assert!((pts[0].duty_smoothness - 0.2).abs() < 1e-12);
        assert!((pts[0].reversals_per_s - 2.0).abs() < 1e-12);
        assert_eq!(pts[0].push_recovery_rate, 1.0);
        assert_eq!(pts[1].upright_rate, 0.5);
        assert_eq!(pts[1].push_recovery_rate, 0.25);
        let panel = panel(&pts);
        assert_eq!(panel.series.len(), 1);
        assert_eq!(panel.series[0].points[1], (0.03, 25.0));
    }

    #[test]
    fn pairs_in_the_wrong_order_or_with_a_missing_controller_are_refused() {
        let chatter = table("tilt10", &[("lqr", &[(false, 0.1)])]);
        let pushes = table("push08", &[("pid", &[(false, 0.0)])]);
        let e = pair_points("x", &pushes, &chatter).unwrap_err().to_string();
        assert!(e.contains("without pushes") && e.contains("push08"), "{e}");
        let e = pair_points("x", &chatter, &chatter)
            .unwrap_err()
            .to_string();
        assert!(e.contains("push recovery") && e.contains("tilt10"), "{e}");
        let e = pair_points("x", &chatter, &pushes).unwrap_err().to_string();
        assert!(e.contains("`lqr` is not in the push table"), "{e}");
    }

    #[test]
    fn a_checkpoint_is_named_by_its_folder_and_file() {
        assert_eq!(short_name("runs/seed0/best.safetensors"), "seed0/best");
        assert_eq!(short_name("lqr"), "lqr");
    }
}
