//! A recorded run of the robot: the log frames (`LOG 1`) with host timestamps, as CSV, the one
//! format `epersist capture` writes and `epersist sysid` / `eval --replay` read.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, bail};
use epersist_firmware::RawSample;
use epersist_firmware::protocol::LogFrame;

/// The column names, in order.
pub const HEADER: &str =
    "host_s,tick,ax,ay,az,gx,gy,gz,pitch_deg,rate_dps,duty_left,duty_right,excitation,battery_v";

/// The first line's prefix, before the key=value settings.
const MAGIC: &str = "# epersist capture";

/// The longest row [`CaptureLog::to_csv`] writes, bytes: the host time and the frame's fourteen
/// fields at their longest decimal forms (an f64 of 24 characters, a u32 of 10, six i16 of 6,
/// six f32 of 16) with the commas and the newline, rounded up.
pub const MAX_ROW: u64 = 192;

/// The largest capture file read, bytes: what `capture`'s longest recording writes fits (it
/// refuses a plan whose log could be larger before recording, [`CaptureLog::max_bytes`]),
/// with room to spare: 300 s at the board's 200 Hz is 11.5 MB at most.
pub const MAX_LOG: u64 = 64 << 20;

/// One frame and when the host read it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogRow {
    /// Seconds since the capture started, host clock.
    pub host_s: f64,
    /// The frame.
    pub frame: LogFrame,
}

/// A capture: its tick rate and the frames in tick order.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureLog {
    /// The robot's control rate, Hz (from its loop contract).
    pub tick_hz: u32,
    /// Frames, ticks strictly increasing (gaps are frames the link lost).
    pub rows: Vec<LogRow>,
}

impl CaptureLog {
    /// Frames the link lost: the gaps in the tick counter.
    pub fn lost_frames(&self) -> u64 {
        self.rows
            .windows(2)
            .map(|w| {
                u64::from(
                    w[1].frame
                        .tick
                        .saturating_sub(w[0].frame.tick)
                        .saturating_sub(1),
                )
            })
            .sum()
    }

    /// Seconds the log covers, by the robot's tick counter.
    pub fn seconds(&self) -> f64 {
        match (self.rows.first(), self.rows.last()) {
            (Some(a), Some(b)) => {
                f64::from(b.frame.tick.saturating_sub(a.frame.tick)) / f64::from(self.tick_hz)
            }
            _ => 0.0,
        }
    }

    /// The CSV text: a settings line, the header, one row per frame.
    pub fn to_csv(&self) -> String {
        let mut s = format!("{MAGIC} tick_hz={}\n{HEADER}\n", self.tick_hz);
        for r in &self.rows {
            let f = &r.frame;
            let [ax, ay, az] = f.raw.accel;
            let [gx, gy, gz] = f.raw.gyro;
            // `{:?}`: the shortest exact form, with an exponent for huge and tiny values, so a
            // row never outgrows MAX_ROW (`{}` writes 1e30 as 31 digits).
            let _ = write!(
                s,
                "{:?},{},{ax},{ay},{az},{gx},{gy},{gz},{:?},{:?},{:?},{:?},{:?},",
                r.host_s, f.tick, f.pitch_deg, f.rate_dps, f.duty_left, f.duty_right, f.excitation
            );
            if let Some(v) = f.battery_v {
                let _ = write!(s, "{v:?}");
            }
            s.push('\n');
        }
        s
    }

    /// Parses CSV text from [`Self::to_csv`]; an error names the line and what is wrong with it.
    pub fn from_csv(text: &str, origin: &str) -> anyhow::Result<Self> {
        let mut lines = text.split_inclusive('\n').enumerate();
        let first = lines
            .next()
            .map(|(_, l)| l.trim_end())
            .with_context(|| format!("{origin} is empty"))?;
        let Some(settings) = first.strip_prefix(MAGIC) else {
            bail!("{origin}:1: not an epersist capture (it starts `{MAGIC} tick_hz=…`)");
        };
        let mut tick_hz = None;
        for kv in settings.split_whitespace() {
            if let Some(v) = kv.strip_prefix("tick_hz=") {
                tick_hz = v.parse::<u32>().ok().filter(|hz| (1..=10_000).contains(hz));
                if tick_hz.is_none() {
                    bail!("{origin}:1: tick_hz `{v}` is not a rate in 1..=10000 Hz");
                }
            }
        }
        let tick_hz = tick_hz.with_context(|| format!("{origin}:1: no tick_hz"))?;
        match lines.next() {
            Some((_, l)) if l.trim_end() == HEADER => {}
            Some((_, l)) => bail!(
                "{origin}:2: the header is `{}`, expected `{HEADER}`",
                l.trim_end()
            ),
            None => bail!("{origin}: no header line"),
        }
        let mut rows: Vec<LogRow> = Vec::new();
        for (i, line) in lines {
            let n = i + 1;
            if !line.ends_with('\n') {
                bail!(
                    "{origin}:{n}: the last line is cut off (no newline): the capture was interrupted"
                );
            }
            let row = parse_row(line.trim_end()).with_context(|| format!("{origin}:{n}"))?;
            if let Some(prev) = rows.last()
                && row.frame.tick <= prev.frame.tick
            {
                bail!(
                    "{origin}:{n}: tick {} does not follow tick {} (the rows are out of order)",
                    row.frame.tick,
                    prev.frame.tick
                );
            }
            rows.push(row);
        }
        Ok(Self { tick_hz, rows })
    }

    /// The most bytes a capture of `seconds` at `tick_hz` can take: its two header lines and a
    /// row of [`MAX_ROW`] bytes per tick, with a second's worth to spare.
    pub fn max_bytes(seconds: f64, tick_hz: u32) -> u64 {
        let rows = (seconds.max(0.0) + 1.0) * f64::from(tick_hz);
        1024 + (rows.ceil() as u64).saturating_mul(MAX_ROW)
    }

    /// Reads a capture file (bounded by [`MAX_LOG`]: a device or a huge file is refused).
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let bytes = epersist_checkpoint::atomic::read_bounded(path, MAX_LOG)
            .with_context(|| format!("reading the capture {}", path.display()))?;
        let text = String::from_utf8(bytes)
            .map_err(|_| anyhow::anyhow!("{}: not UTF-8 text", path.display()))?;
        Self::from_csv(&text, &path.display().to_string())
    }
}

fn parse_row(line: &str) -> anyhow::Result<LogRow> {
    let f: Vec<&str> = line.split(',').collect();
    let want = HEADER.split(',').count();
    if f.len() != want {
        bail!("{} fields, a row has {want}", f.len());
    }
    let name = |k: usize| HEADER.split(',').nth(k).unwrap_or("?");
    let real = |k: usize| -> anyhow::Result<f32> {
        match f[k].trim().parse::<f32>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => bail!("{} `{}` is not a finite number", name(k), f[k]),
        }
    };
    let int = |k: usize| -> anyhow::Result<i16> {
        f[k].trim()
            .parse::<i16>()
            .with_context(|| format!("{} `{}` is not a raw count (−32768..32767)", name(k), f[k]))
    };
    let host_s = f[0]
        .trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && *v >= 0.0)
        .with_context(|| format!("host_s `{}` is not a time in seconds", f[0]))?;
    let tick = f[1]
        .trim()
        .parse::<u32>()
        .with_context(|| format!("tick `{}` is not a tick count", f[1]))?;
    let duty = |k: usize| -> anyhow::Result<f32> {
        let v = real(k)?;
        if v.abs() > 1.0 {
            bail!("{} {v} is outside [−1, 1]", name(k));
        }
        Ok(v)
    };
    Ok(LogRow {
        host_s,
        frame: LogFrame {
            tick,
            raw: RawSample {
                accel: [int(2)?, int(3)?, int(4)?],
                gyro: [int(5)?, int(6)?, int(7)?],
            },
            pitch_deg: real(8)?,
            rate_dps: real(9)?,
            duty_left: duty(10)?,
            duty_right: duty(11)?,
            excitation: duty(12)?,
            battery_v: if f[13].trim().is_empty() {
                None
            } else {
                Some(real(13)?)
            },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log() -> CaptureLog {
        let frame = |tick: u32| LogFrame {
            tick,
            raw: RawSample {
                accel: [1, -2, 16000],
                gyro: [3, -4, 5],
            },
            pitch_deg: 1.25,
            rate_dps: -3.5,
            duty_left: 0.3125,
            duty_right: -0.25,
            excitation: 0.15,
            battery_v: if tick.is_multiple_of(2) {
                Some(7.4)
            } else {
                None
            },
        };
        CaptureLog {
            tick_hz: 200,
            rows: [10, 11, 13]
                .iter()
                .map(|&t| LogRow {
                    host_s: f64::from(t) * 0.005,
                    frame: frame(t),
                })
                .collect(),
        }
    }

    #[test]
    fn a_capture_round_trips_and_counts_its_lost_frames() {
        let l = log();
        let back = CaptureLog::from_csv(&l.to_csv(), "t.csv").unwrap();
        assert_eq!(back, l);
        assert_eq!(back.lost_frames(), 1);
        assert!((back.seconds() - 0.015).abs() < 1e-12);
    }

    #[test]
    fn broken_files_are_refused_naming_the_line() {
        let text = log().to_csv();
        let err = |t: &str| format!("{:#}", CaptureLog::from_csv(t, "t.csv").unwrap_err());
        assert!(err(&text[..text.len() - 5]).contains("t.csv:5: the last line is cut off"));
        assert!(err("hello\n").contains("t.csv:1: not an epersist capture"));
        assert!(err("").contains("empty"));
        let garbled = text.replacen("16000", "16x00", 2);
        assert!(
            err(&garbled).contains("t.csv:3: az `16x00`"),
            "{}",
            err(&garbled)
        );
        let swapped = text.replacen(",11,", ",9,", 1);
        assert!(err(&swapped).contains("t.csv:4: tick 9 does not follow tick 10"));
        let short = text.replacen(",0.15,", ",", 1);
        assert!(err(&short).contains("t.csv:3: 13 fields"));
        let nan = text.replacen("1.25", "NaN", 1);
        assert!(err(&nan).contains("pitch_deg `NaN`"));
        let big = text.replacen("0.3125", "1.5", 1);
        assert!(err(&big).contains("duty_left 1.5 is outside"));
        let header = text.replacen("excitation", "exc", 1);
        assert!(err(&header).contains("t.csv:2: the header"));
    }
}
