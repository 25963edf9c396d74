//! The per-episode table `eval --episodes-csv` writes and `compare` reads: one row per
//! controller and episode, every value an episode's measures are averaged from, so a
//! comparison can tell a difference between controllers from the spread between episodes or
//! between training seeds.

use std::path::Path;

use anyhow::{Context, bail};

use crate::envs::Scenario;
use crate::episodes::EpisodeResult;
use crate::metrics::EpisodeMetrics;

/// The header line, column by column.
pub const HEADER: &str = "controller,scenario,seed,fell,return,length,metrics_seconds,drift_m,settling_time_s,overshoot_deg,oscillations,distance_m,effort,smoothness,duty_smoothness,rms_pitch_deg,speed_rms_error_mps,reversals_per_s,steady_duty_smoothness";

/// The header of the tables written before the chatter measures (`reversals_per_s`,
/// `steady_duty_smoothness`): `eval` replaces such a table, and `compare` says to write it
/// again.
const HEADER_BEFORE_REVERSALS: &str = "controller,scenario,seed,fell,return,length,metrics_seconds,drift_m,settling_time_s,overshoot_deg,oscillations,distance_m,effort,smoothness,duty_smoothness,rms_pitch_deg,speed_rms_error_mps";

/// One controller's episodes, as one evaluation ran them.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerEpisodes {
    /// The controller, as `eval` names it.
    pub name: String,
    /// Its episodes, in the evaluation's order.
    pub episodes: Vec<EpisodeResult>,
}

/// An evaluation's episodes: its scenario (None: the environment's own resets) and every
/// controller's episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeTable {
    /// What the episodes started from (`eval --scenario`), `reset` for none.
    pub scenario: String,
    /// The controllers, in the evaluation's order.
    pub controllers: Vec<ControllerEpisodes>,
}

/// How a scenario is written in the table (`reset` for the environment's own resets).
pub fn scenario_name(scenario: Option<Scenario>) -> String {
    scenario.map_or("reset", Scenario::name).to_string()
}

/// The table as CSV text.
pub fn to_csv(table: &EpisodeTable) -> String {
    let o = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    let mut s = format!("{HEADER}\n");
    for c in &table.controllers {
        let name = format!("\"{}\"", c.name.replace('"', "\"\""));
        for e in &c.episodes {
            let m = &e.metrics;
            s += &format!(
                "{name},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                table.scenario,
                e.seed,
                u8::from(e.terminated),
                e.ret,
                e.len,
                e.metrics_seconds,
                e.drift_m,
                o(m.settling_time_s),
                m.overshoot_deg,
                m.oscillations,
                m.distance_m,
                m.effort,
                m.smoothness,
                m.duty_smoothness,
                o(m.rms_pitch_deg),
                o(m.speed_rms_error_mps),
                m.reversals_per_s,
                m.steady_duty_smoothness,
            );
        }
    }
    s
}

/// Splits a line into fields: the first may be quoted (`""` inside it is one quote).
fn fields(line: &str) -> Option<Vec<String>> {
    let mut out = Vec::new();
    let rest = if let Some(quoted) = line.strip_prefix('"') {
        let mut name = String::new();
        let mut chars = quoted.char_indices().peekable();
        let mut end = None;
        while let Some((i, c)) = chars.next() {
            if c == '"' {
                if chars.peek().map(|&(_, n)| n) == Some('"') {
                    name.push('"');
                    chars.next();
                } else {
                    end = Some(i + 1);
                    break;
                }
            } else {
                name.push(c);
            }
        }
        out.push(name);
        quoted[end?..].strip_prefix(',')?
    } else {
        let (name, rest) = line.split_once(',')?;
        out.push(name.to_string());
        rest
    };
    out.extend(rest.split(',').map(str::to_string));
    Some(out)
}

/// Largest magnitude a value of the table may have: far beyond any episode's.
const MAX_VALUE: f64 = 1e9;

/// Reads a table from CSV text; errors name the line (1-based) and the column.
pub fn from_csv(text: &str) -> anyhow::Result<EpisodeTable> {
    // A spreadsheet that saved the table may have put a byte-order mark before it.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim_end() == HEADER => {}
        Some((_, h)) if h.trim_end() == HEADER_BEFORE_REVERSALS => bail!(
            "line 1: an `eval --episodes-csv` table from before the chatter measures (it lacks reversals_per_s and steady_duty_smoothness): run that `eval --episodes-csv` again"
        ),
        Some((_, h)) => bail!(
            "line 1: not an `eval --episodes-csv` table (its header is `{}`, expected `{HEADER}`)",
            h.chars().take(80).collect::<String>()
        ),
        None => bail!("empty file: not an `eval --episodes-csv` table"),
    }
    let columns: Vec<&str> = HEADER.split(',').collect();
    let mut scenario: Option<String> = None;
    let mut controllers: Vec<ControllerEpisodes> = Vec::new();
    for (i, line) in lines {
        let n = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let f = fields(line.trim_end()).with_context(|| {
            format!(
                "line {n}: the controller's quoted name does not end, or no comma follows its closing quote"
            )
        })?;
        if f.len() != columns.len() {
            bail!(
                "line {n}: {} fields, expected {} ({HEADER})",
                f.len(),
                columns.len()
            );
        }
        let num = |k: usize| -> anyhow::Result<f64> {
            let v: f64 = f[k]
                .trim()
                .parse()
                .with_context(|| format!("line {n}: {} `{}` is not a number", columns[k], f[k]))?;
            if !v.is_finite() {
                bail!("line {n}: {} is {v}: not a finite number", columns[k]);
            }
            // No episode gives a return, a distance or a time this large; the comparison's sums
            // and printing would overflow or fill the screen.
            if v.abs() > MAX_VALUE {
                bail!(
                    "line {n}: {} is {}: beyond ±{MAX_VALUE:e}, not an episode's value",
                    columns[k],
                    f[k].trim()
                );
            }
            Ok(v)
        };
        // Every column but the return is a time, a distance, an angle, a count or a mean of
        // squares or of magnitudes: none is negative for any episode.
        let amount = |k: usize| -> anyhow::Result<f64> {
            let v = num(k)?;
            if v < 0.0 {
                bail!(
                    "line {n}: {} is {}: negative, which an episode cannot give",
                    columns[k],
                    f[k].trim()
                );
            }
            Ok(v)
        };
        let opt = |k: usize| -> anyhow::Result<Option<f64>> {
            if f[k].trim().is_empty() {
                Ok(None)
            } else {
                amount(k).map(Some)
            }
        };
        let whole = |k: usize| -> anyhow::Result<u64> {
            f[k].trim().parse().with_context(|| {
                format!("line {n}: {} `{}` is not a whole number", columns[k], f[k])
            })
        };
        let fell = match f[3].trim() {
            "0" => false,
            "1" => true,
            other => bail!("line {n}: fell `{other}` is neither 0 nor 1"),
        };
        match &scenario {
            None => scenario = Some(f[1].clone()),
            Some(s) if *s != f[1] => bail!(
                "line {n}: scenario `{}` where the table's earlier rows are `{s}`: one table holds one evaluation",
                f[1]
            ),
            Some(_) => {}
        }
        let oscillations = whole(10)?;
        let episode = EpisodeResult {
            seed: whole(2)?,
            terminated: fell,
            ret: num(4)?,
            len: u32::try_from(whole(5)?).with_context(|| format!("line {n}: length too large"))?,
            metrics_seconds: amount(6)?,
            drift_m: amount(7)?,
            metrics: EpisodeMetrics {
                settling_time_s: opt(8)?,
                overshoot_deg: amount(9)?,
                oscillations: u32::try_from(oscillations)
                    .with_context(|| format!("line {n}: oscillations too large"))?,
                distance_m: amount(11)?,
                effort: amount(12)?,
                smoothness: amount(13)?,
                duty_smoothness: amount(14)?,
                reversals_per_s: amount(17)?,
                steady_duty_smoothness: amount(18)?,
                rms_pitch_deg: opt(15)?,
                speed_rms_error_mps: opt(16)?,
            },
            // The table holds the balance metrics; the path metrics are `eval`'s report's.
            path: None,
            trace: None,
        };
        match controllers.iter_mut().find(|c| c.name == f[0]) {
            Some(c) if c.episodes.iter().any(|e| e.seed == episode.seed) => bail!(
                "line {n}: `{}` has episode seed {} twice: one table holds each controller's episode once",
                f[0],
                episode.seed
            ),
            Some(c) => c.episodes.push(episode),
            None => controllers.push(ControllerEpisodes {
                name: f[0].clone(),
                episodes: vec![episode],
            }),
        }
    }
    let Some(scenario) = scenario else {
        bail!("no episodes: the table has only its header");
    };
    Ok(EpisodeTable {
        scenario,
        controllers,
    })
}

/// Refuses controller names a table cannot hold: one repeated (its episodes would merge) or
/// one with a line break in it (it would break its rows).
pub fn check_names<'a>(names: impl IntoIterator<Item = &'a str>) -> anyhow::Result<()> {
    let mut seen = std::collections::HashSet::new();
    for name in names {
        if name.contains(['\n', '\r']) {
            bail!(
                "controller `{}` has a line break in its name",
                name.escape_debug()
            );
        }
        if !seen.insert(name) {
            bail!("controller `{name}` is listed twice: a table names each controller once");
        }
    }
    Ok(())
}

/// Whether a file whose first line is `first_line` is such a table (what `eval` may replace).
pub fn is_table(first_line: &str) -> bool {
    let h = first_line.trim_end();
    h == HEADER || h == HEADER_BEFORE_REVERSALS
}

/// Reads the table at `path` (a regular file, as large as a checkpoint may be); errors name
/// the file.
pub fn read(path: &Path) -> anyhow::Result<EpisodeTable> {
    use epersist_checkpoint::atomic::{MAX_READ, read_bounded};
    let text = read_bounded(path, MAX_READ)
        .and_then(|b| {
            String::from_utf8(b)
                .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
        })
        .with_context(|| format!("cannot read {}", path.display()))?;
    from_csv(&text).with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_table_from_before_the_chatter_measures_is_replaceable_and_named_when_read() {
        assert!(is_table(HEADER_BEFORE_REVERSALS) && is_table(HEADER));
        let old = format!("{HEADER_BEFORE_REVERSALS}\npid,tilt10,1,0,1,1,1,0,,0,0,0,0,0,0,,\n");
        let e = format!("{:#}", from_csv(&old).unwrap_err());
        assert!(
            e.contains("before the chatter measures") && e.contains("again"),
            "{e}"
        );
    }

    fn episode(seed: u64, fell: bool, settled: Option<f64>) -> EpisodeResult {
        EpisodeResult {
            seed,
            ret: 812.25,
            len: 1000,
            terminated: fell,
            drift_m: 0.1 + seed as f64 * 1e-3,
            metrics: EpisodeMetrics {
                settling_time_s: settled,
                overshoot_deg: 1.0 / 3.0,
                oscillations: 7,
                distance_m: 0.05,
                effort: 1e-3,
                smoothness: 0.02,
                duty_smoothness: 0.04,
                reversals_per_s: 0.0,
                steady_duty_smoothness: 0.04,
                rms_pitch_deg: settled.map(|_| 0.3),
                speed_rms_error_mps: None,
            },
            path: None,
            metrics_seconds: 10.0,
            trace: None,
        }
    }

    #[test]
    fn a_table_reads_back_exactly_and_bad_rows_are_refused_by_line() {
        let table = EpisodeTable {
            scenario: "push".into(),
            controllers: vec![
                ControllerEpisodes {
                    name: "runs/a,b \"x\"/best.safetensors".into(),
                    episodes: vec![episode(7, false, Some(0.5)), episode(8, true, None)],
                },
                ControllerEpisodes {
                    name: "pid".into(),
                    episodes: vec![episode(7, false, Some(0.25))],
                },
            ],
        };
        let text = to_csv(&table);
        assert_eq!(from_csv(&text).unwrap(), table);
        let err = |t: &str| format!("{:#}", from_csv(t).unwrap_err());
        assert!(err("").contains("empty"));
        assert!(err("a,b\n").contains("line 1"));
        assert!(err(&format!("{HEADER}\n")).contains("no episodes"));
        let row = text.lines().nth(1).unwrap();
        let cut = &row[..row.len() - 5];
        assert!(err(&format!("{HEADER}\n{row}\n{cut}\n")).contains("line 3"));
        let nan = row.replacen(",812.25,", ",NaN,", 1);
        assert!(err(&format!("{HEADER}\n{nan}\n")).contains("return is NaN"));
        let negative = row.replacen(",0.05,", ",-0.05,", 1);
        let e = err(&format!("{HEADER}\n{negative}\n"));
        assert!(e.contains("distance_m is -0.05: negative"), "{e}");
        let huge = row.replacen(",812.25,", ",1e300,", 1);
        let e = err(&format!("{HEADER}\n{huge}\n"));
        assert!(e.contains("return is 1e300: beyond"), "{e}");
        let fell = row.replacen(",push,7,0,", ",push,7,2,", 1);
        assert!(err(&format!("{HEADER}\n{fell}\n")).contains("fell `2`"));
        let other = row.replacen(",push,", ",track,", 1);
        assert!(err(&format!("{HEADER}\n{row}\n{other}\n")).contains("line 3: scenario `track`"));
        assert!(err(&format!("{HEADER}\n\"open,push\n")).contains("line 2"));
        let twice = format!("{HEADER}\n{row}\n{row}\n");
        assert!(err(&twice).contains("line 3") && err(&twice).contains("seed 7 twice"));
        let crlf = text.replace('\n', "\r\n");
        assert_eq!(from_csv(&crlf).unwrap(), table);
        assert_eq!(from_csv(&format!("\u{feff}{text}")).unwrap(), table);
        assert!(check_names(["pid", "a", "pid"]).is_err());
        assert!(check_names(["a\nb"]).is_err());
        assert!(check_names(["pid", "lqr"]).is_ok());
    }
}
