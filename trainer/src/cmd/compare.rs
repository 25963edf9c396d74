//! `epersist compare A.csv B.csv`: whether the controllers of one evaluation are better or worse
//! than those of another on each `eval` measure, beyond what chance explains.
//!
//! Two sets of policies trained with different seeds differ on every mean by their seeds alone
//! (the default recipe's seeds 0–4 and 5–9 on its own robot: each five's means are worse than
//! the other's on 24 and on 10 of the 34, none of it significant), so "no mean worse" cannot tell
//! a real loss from a seed's. Each table is an
//! `eval --episodes-csv` of the same episodes (same `--episodes`, `--seed`, `--scenario`):
//! - with more than one controller on a side, the unit is the controller (a training seed, or a
//!   tuning seed): each controller's mean is one value, and the difference of the two sides'
//!   means is tested against every way of dealing those values into two groups of the same
//!   sizes;
//! - with one controller on each side, the unit is the episode: the two controllers ran the
//!   same seeded episodes (the same robot draws, starts and pushes), so each episode's
//!   difference is one value, tested against every assignment of their signs. The measures
//!   `eval` averages over the settled episodes pair the episodes both settled, and those that
//!   end with a fall (all but the rates) the episodes both stayed up in.
//!
//! A controller that fell in every episode has no value of the measures that end with its
//! falls (as [`epersist_evaluation::shortfall`] holds `tune-pid --no-regression` candidates only to such a
//! start's rates): a run that stays up 20 s is not compared with a fall on drift or effort.
//!
//! A measure is worse (better) when the one-sided p-value of a difference that large in that
//! direction is under `--alpha`, each measure tested on its own (no correction for testing
//! many: a loss is flagged more readily, not less).

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use serde::Serialize;

use epersist_evaluation::episode_table::{self, ControllerEpisodes, EpisodeTable};
use epersist_evaluation::shortfall::{MeasureValue, Measures, is_worse};
use epersist_evaluation::significance::{self, Test};

/// Arguments of `epersist compare`.
#[derive(Debug, Clone, Args)]
pub struct CompareArgs {
    /// The controllers judged: an `eval --episodes-csv` table.
    pub a: PathBuf,
    /// Those they are judged against: a table of the same episodes.
    pub b: PathBuf,
    /// One-sided significance level of a difference.
    #[arg(long, default_value_t = 0.05)]
    pub alpha: f64,
    /// Random permutations where there are too many to count them all.
    #[arg(long, default_value_t = 20_000, value_parser = clap::value_parser!(u32).range(100..=10_000_000))]
    pub rounds: u32,
    /// Seed of the random permutations.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object on the last line.
    #[arg(long)]
    pub json: bool,
}

/// What one value of a comparison is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unit {
    /// Each controller's mean (more than one controller on a side).
    Controller,
    /// Each episode's difference (one controller on each side).
    Episode,
}

/// How A stands against B on one measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Better beyond chance.
    Better,
    /// Worse beyond chance.
    Worse,
    /// No difference chance does not explain.
    Alike,
}

/// One measure's comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MeasureComparison {
    /// The measure, as `eval`'s CSV names it.
    pub measure: &'static str,
    /// Whether higher values are better (the rates).
    pub higher_is_better: bool,
    /// The mean of A's values compared: of its controllers' means, or of the paired episodes
    /// (those both settled for settling, distance and RMS, those both stayed up in for the
    /// measures that end with a fall; so it may differ from `eval`'s).
    pub a: f64,
    /// The same of B's.
    pub b: f64,
    /// Values compared per side (controllers, or paired episodes).
    pub n: (usize, usize),
    /// One-sided p-value of A being worse.
    pub p_worse: f64,
    /// One-sided p-value of A being better.
    pub p_better: f64,
    /// Every permutation counted (else a random sample).
    pub exact: bool,
    /// The smallest p-value these sizes allow: at or above `alpha`, no verdict but alike is
    /// possible.
    pub smallest_p: f64,
    /// The verdict at `alpha`.
    pub verdict: Verdict,
}

/// The whole comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CompareReport {
    /// The scenario both tables ran.
    pub scenario: String,
    /// What one value is.
    pub unit: Unit,
    /// The significance level.
    pub alpha: f64,
    /// Controllers on each side.
    pub controllers: (usize, usize),
    /// Every measure both sides have.
    pub measures: Vec<MeasureComparison>,
    /// The measures a side has no value of (nothing settled, no command, or paired episodes
    /// of which none has it on both sides).
    pub not_compared: Vec<&'static str>,
}

impl CompareReport {
    /// The measures with this verdict.
    pub fn with(&self, verdict: Verdict) -> Vec<&'static str> {
        self.measures
            .iter()
            .filter(|m| m.verdict == verdict)
            .map(|m| m.measure)
            .collect()
    }
}

/// Tables of at least this many episodes in all get a line on stderr before the tests run.
const PROGRESS_ROWS: usize = 2_000;

/// Refuses tables that did not run the same episodes.
fn check_same_episodes(
    a: &EpisodeTable,
    b: &EpisodeTable,
    args: &CompareArgs,
) -> anyhow::Result<()> {
    if a.scenario != b.scenario {
        bail!(
            "{} ran scenario `{}` and {} `{}`: compare evaluations of the same scenario",
            args.a.display(),
            a.scenario,
            args.b.display(),
            b.scenario
        );
    }
    let seeds = |c: &ControllerEpisodes| c.episodes.iter().map(|e| e.seed).collect::<Vec<_>>();
    let first = seeds(&a.controllers[0]);
    for (path, table) in [(&args.a, a), (&args.b, b)] {
        for c in &table.controllers {
            if seeds(c) != first {
                bail!(
                    "{}: `{}` ran other episodes than `{}` of {} ({} against {} episodes, or other seeds): compare evaluations of the same episodes (the same eval --episodes and --seed)",
                    path.display(),
                    c.name,
                    a.controllers[0].name,
                    args.a.display(),
                    c.episodes.len(),
                    first.len()
                );
            }
        }
    }
    Ok(())
}

/// Orients a test on a measure: (p of A worse, p of A better).
fn oriented(t: Test, higher_is_better: bool) -> (f64, f64) {
    if higher_is_better {
        (t.p_less, t.p_greater)
    } else {
        (t.p_greater, t.p_less)
    }
}

/// Each episode's measures, episode by episode (a one-episode [`Measures`] holds exactly the
/// values `eval` averages), None where the episode has none: not settled, no command, or fallen
/// (the measures that end with the fall).
fn per_episode(c: &ControllerEpisodes) -> Vec<Vec<MeasureValue>> {
    c.episodes
        .iter()
        .map(|e| Measures::of(std::slice::from_ref(e)).held_values())
        .collect()
}

/// Compares two tables (see the module docs).
pub fn compare_tables(
    a: &EpisodeTable,
    b: &EpisodeTable,
    args: &CompareArgs,
) -> anyhow::Result<CompareReport> {
    if !(args.alpha > 0.0 && args.alpha < 0.5) {
        bail!("--alpha {} must be in (0, 0.5)", args.alpha);
    }
    for (path, t) in [(&args.a, a), (&args.b, b)] {
        if t.controllers.is_empty() {
            bail!("{}: no controllers to compare", path.display());
        }
    }
    check_same_episodes(a, b, args)?;
    let unit = if a.controllers.len() == 1 && b.controllers.len() == 1 {
        Unit::Episode
    } else {
        Unit::Controller
    };
    // Per value compared: a controller's measures, or an episode's.
    let rows = |t: &EpisodeTable| -> Vec<Vec<MeasureValue>> {
        match unit {
            Unit::Controller => t
                .controllers
                .iter()
                .map(|c| Measures::of(&c.episodes).held_values())
                .collect(),
            Unit::Episode => per_episode(&t.controllers[0]),
        }
    };
    let (ra, rb) = (rows(a), rows(b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (mut measures, mut not_compared) = (Vec::new(), Vec::new());
    for (k, template) in ra[0].iter().enumerate() {
        let column = |r: &[Vec<MeasureValue>]| -> Vec<Option<f64>> {
            r.iter().map(|v| v[k].value).collect()
        };
        let (ca, cb) = (column(&ra), column(&rb));
        // Episodes pair where both have the value; controllers are values each on their own.
        let (va, vb): (Vec<f64>, Vec<f64>) = match unit {
            Unit::Episode => ca
                .iter()
                .zip(&cb)
                .filter_map(|(x, y)| Some(((*x)?, (*y)?)))
                .unzip(),
            Unit::Controller => (
                ca.iter().flatten().copied().collect(),
                cb.iter().flatten().copied().collect(),
            ),
        };
        let seed = args.seed.wrapping_add(k as u64);
        let test = if va.is_empty() || vb.is_empty() {
            None
        } else {
            match unit {
                Unit::Controller => significance::two_sample(&va, &vb, args.rounds, seed),
                Unit::Episode => {
                    let d: Vec<f64> = va.iter().zip(&vb).map(|(x, y)| x - y).collect();
                    significance::paired(&d, args.rounds, seed)
                }
            }
        };
        let Some(test) = test else {
            not_compared.push(template.measure);
            continue;
        };
        let (p_worse, p_better) = oriented(test, template.higher_is_better);
        let verdict = if p_worse < args.alpha {
            Verdict::Worse
        } else if p_better < args.alpha {
            Verdict::Better
        } else {
            Verdict::Alike
        };
        measures.push(MeasureComparison {
            measure: template.measure,
            higher_is_better: template.higher_is_better,
            a: mean(&va),
            b: mean(&vb),
            n: (va.len(), vb.len()),
            p_worse,
            p_better,
            exact: test.exact,
            smallest_p: test.smallest_p,
            verdict,
        });
    }
    Ok(CompareReport {
        scenario: a.scenario.clone(),
        unit,
        alpha: args.alpha,
        controllers: (a.controllers.len(), b.controllers.len()),
        measures,
        not_compared,
    })
}

/// Runs `epersist compare`.
pub fn compare(args: &CompareArgs) -> anyhow::Result<CompareReport> {
    let (mut a, mut b) = (episode_table::read(&args.a)?, episode_table::read(&args.b)?);
    // An episode is its seed, wherever its row is: a sorted or shuffled copy compares alike.
    for c in a.controllers.iter_mut().chain(b.controllers.iter_mut()) {
        c.episodes.sort_by_key(|e| e.seed);
    }
    let rows: usize = [&a, &b]
        .iter()
        .flat_map(|t| &t.controllers)
        .map(|c| c.episodes.len())
        .sum();
    // Permutation tests over many rows take a while: say so, on stderr, before the wait.
    if rows >= PROGRESS_ROWS {
        eprintln!(
            "compare: {rows} episodes, {} permutation rounds a measure; this takes a while",
            args.rounds
        );
    }
    let report = compare_tables(&a, &b, args)?;
    let unit = match report.unit {
        Unit::Controller => "each controller's mean is one value (its seed)",
        Unit::Episode => "each episode's difference is one value (the same episodes, paired)",
    };
    let count = |n: usize| format!("{n} controller{}", if n == 1 { "" } else { "s" });
    println!(
        "scenario {}: A = {} ({}) against B = {} ({}); {unit}; one-sided permutation tests at {}",
        report.scenario,
        args.a.display(),
        count(report.controllers.0),
        args.b.display(),
        count(report.controllers.1),
        report.alpha
    );
    println!(
        "{:<20} {:>11} {:>11} {:>9} {:>9} {:>9}  verdict",
        "measure", "A", "B", "n", "p worse", "p better"
    );
    for m in &report.measures {
        println!(
            "{:<20} {:>11.5} {:>11.5} {:>9} {:>9.4} {:>9.4}  {}",
            m.measure,
            m.a,
            m.b,
            format!("{}/{}", m.n.0, m.n.1),
            m.p_worse,
            m.p_better,
            match m.verdict {
                Verdict::Better => "A better",
                Verdict::Worse => "A WORSE",
                Verdict::Alike => "alike",
            }
        );
    }
    if !report.not_compared.is_empty() {
        println!(
            "not compared (a side has no value: nothing settled, no command, or only falls): {}",
            report.not_compared.join(", ")
        );
    }
    let powerless: Vec<&str> = report
        .measures
        .iter()
        .filter(|m| m.smallest_p >= report.alpha)
        .map(|m| m.measure)
        .collect();
    if !powerless.is_empty() {
        println!(
            "warning: too few values for any p under {} on {}: those can only be alike (more controllers or episodes a side)",
            report.alpha,
            powerless.join(", ")
        );
    }
    let worse = report.with(Verdict::Worse);
    let better = report.with(Verdict::Better);
    let lost_means: Vec<&str> = report
        .measures
        .iter()
        .filter(|m| is_worse(m.higher_is_better, m.a, m.b))
        .map(|m| m.measure)
        .collect();
    if worse.is_empty() {
        println!(
            "A is worse on no measure and better on {} of {}{}",
            better.len(),
            report.measures.len(),
            if better.is_empty() {
                String::new()
            } else {
                format!(": {}", better.join(", "))
            }
        );
    } else {
        println!(
            "A is worse on {}; better on {} of {}",
            worse.join(", "),
            better.len(),
            report.measures.len()
        );
    }
    if !lost_means.is_empty() {
        println!(
            "means alone (no test): A's is worse on {}",
            lost_means.join(", ")
        );
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use epersist_evaluation::episodes::EpisodeResult;
    use epersist_evaluation::metrics::EpisodeMetrics;

    /// A controller whose episodes (seeds 0–3) oscillate `osc` times and drift `drift` m.
    fn controller(name: &str, osc: u32, drift: f64) -> ControllerEpisodes {
        ControllerEpisodes {
            name: name.into(),
            episodes: (0..4)
                .map(|seed| EpisodeResult {
                    seed,
                    ret: 900.0,
                    len: 1000,
                    terminated: false,
                    drift_m: drift + 0.01 * seed as f64,
                    metrics: EpisodeMetrics {
                        settling_time_s: Some(0.2),
                        overshoot_deg: 1.0,
                        oscillations: osc + seed as u32,
                        distance_m: 0.01,
                        effort: 0.01,
                        smoothness: 0.01,
                        duty_smoothness: 0.02,
                        reversals_per_s: 0.0,
                        steady_duty_smoothness: 0.02,
                        rms_pitch_deg: Some(0.3),
                        speed_rms_error_mps: None,
                    },
                    path: None,
                    metrics_seconds: 10.0,
                    trace: None,
                })
                .collect(),
        }
    }

    /// The command's settings at 5 %.
    fn args() -> CompareArgs {
        CompareArgs {
            a: "a.csv".into(),
            b: "b.csv".into(),
            alpha: 0.05,
            rounds: 1000,
            seed: 0,
            json: false,
        }
    }

    fn table(controllers: Vec<ControllerEpisodes>) -> EpisodeTable {
        EpisodeTable {
            scenario: "reset".into(),
            controllers,
        }
    }

    #[test]
    fn sets_of_controllers_compare_by_their_means_one_per_seed() {
        let args = args();
        // Four seeds a side: A oscillates less with every seed, and drifts alike (its seeds
        // straddle B's).
        let a = table(
            (0..4)
                .map(|s| controller(&format!("a{s}"), 5 + s, [0.05, 0.2, 0.07, 0.18][s as usize]))
                .collect(),
        );
        let b = table(
            (0..4)
                .map(|s| {
                    controller(
                        &format!("b{s}"),
                        50 + s,
                        [0.1, 0.12, 0.15, 0.11][s as usize],
                    )
                })
                .collect(),
        );
        let r = compare_tables(&a, &b, &args).unwrap();
        assert_eq!(r.unit, Unit::Controller);
        let by = |name: &str| r.measures.iter().find(|m| m.measure == name).unwrap();
        let osc = by("oscillations");
        // All four of A below all four of B: 1 deal of C(8, 4) = 70 is as extreme.
        assert_eq!(osc.n, (4, 4));
        assert!((osc.p_better - 1.0 / 70.0).abs() < 1e-12, "{osc:?}");
        assert_eq!(osc.verdict, Verdict::Better);
        assert_eq!(by("drift_m").verdict, Verdict::Alike);
        // Speed error: neither side had a command, so it is not compared.
        assert!(
            r.measures
                .iter()
                .all(|m| m.measure != "speed_rms_error_mps")
        );
        assert_eq!(r.not_compared, vec!["speed_rms_error_mps"]);
        // Four a side: 1/70 is reachable at 5 %.
        assert!(osc.smallest_p < args.alpha);
        assert_eq!(r.with(Verdict::Worse), Vec::<&str>::new());
        let back = compare_tables(&b, &a, &args).unwrap();
        assert_eq!(back.with(Verdict::Worse), vec!["oscillations"]);
    }

    #[test]
    fn falls_are_compared_by_the_rates_and_not_as_drift_or_effort() {
        let args = args();
        let up = controller("up", 5, 0.5);
        let mut fell = controller("fell", 2, 0.1);
        for e in &mut fell.episodes {
            e.terminated = true;
            e.metrics.settling_time_s = None;
            e.metrics.rms_pitch_deg = None;
        }
        // One a side, every episode of B a fall: only the rates pair, and A's drift (0.5 m
        // against its falls' 0.1) is not held against it.
        let r =
            compare_tables(&table(vec![up.clone()]), &table(vec![fell.clone()]), &args).unwrap();
        let compared: Vec<&str> = r.measures.iter().map(|m| m.measure).collect();
        assert_eq!(compared, ["success_rate", "settled_rate"]);
        assert!(r.not_compared.contains(&"drift_m") && r.not_compared.contains(&"effort"));
        // B falls in two episodes of four: its other two pair with A's on drift.
        let mut half = controller("half", 5, 0.1);
        for e in &mut half.episodes[..2] {
            e.terminated = true;
        }
        let r = compare_tables(&table(vec![up]), &table(vec![half]), &args).unwrap();
        let drift = r.measures.iter().find(|m| m.measure == "drift_m").unwrap();
        assert_eq!(drift.n, (2, 2));
        assert!((drift.b - (0.1 + 0.025)).abs() < 1e-12, "{drift:?}");
    }
}
