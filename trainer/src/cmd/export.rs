//! `epersist export`: a checkpoint → fixed-point Rust source, with its error measured against
//! the float policy on rollout states. A robot policy's source carries its loop contract for the
//! robot's firmware; any other (CartPole's) invokes `epersist_qmlp::q_policy!` only, for any
//! microcontroller crate.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use epersist_checkpoint::{Checkpoint, Policy};
use epersist_export::check::ExportCheck;
use epersist_export::quantize::{
    QFormat, Quantized, firmware_source, fnv1a64, loop_of, policy_source, quantize,
};
use serde::Serialize;

use epersist_config::train::TrainConfig;
use epersist_evaluation::envs::{SimEnv, WithEnv, with_env};

/// Calibration episodes start here; report episodes follow them.
pub const EXPORT_SEED_OFFSET: u64 = 4_000_000;

/// Arguments of `epersist export`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// The checkpoint to export.
    pub checkpoint: PathBuf,
    /// Weight precision: q15 (16-bit) or q7 (8-bit).
    #[arg(long, default_value = "q15")]
    pub format: QFormat,
    /// Where to write the Rust source (default: beside the checkpoint, `<name>.<format>.rs`).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Also print one JSON object on the last line.
    #[arg(long)]
    pub report: bool,
    /// Rollout episodes for calibration and, as many again on other seeds, for the report.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub episodes: u32,
}

/// What the export measured.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    /// The source file written.
    pub out: String,
    /// Weight format.
    pub format: QFormat,
    /// The comparison with the float policy on the report states (rollouts on seeds not used
    /// for calibration): its fields stand in the report itself (`states`,
    /// `max_abs_error_frac`, `mean_abs_error_frac`, and `argmax` for a discrete policy).
    #[serde(flatten)]
    pub check: ExportCheck,
    /// Flash bytes of the policy data.
    pub flash_bytes: usize,
    /// RAM bytes per inference.
    pub ram_bytes: usize,
    /// Multiply-accumulates per inference.
    pub macs: usize,
    /// The loop contract the chip will run (the exported `LOOP`; robot policies).
    #[serde(rename = "loop", skip_serializing_if = "Option::is_none")]
    pub loop_config: Option<epersist_firmware::LoopConfig>,
}

/// Observations of the float policy's rollouts, one episode per seed.
struct Rollouts<'a> {
    policy: &'a Policy,
    seeds: &'a [u64],
}

impl WithEnv for Rollouts<'_> {
    type Output = Vec<Vec<f32>>;
    fn run<E: SimEnv, F: Fn() -> E + Sync>(self, make: F) -> anyhow::Result<Self::Output> {
        Ok(epersist_agent::export::rollout_states(
            self.policy,
            make,
            self.seeds,
        )?)
    }
}

/// Rollout observations of `ck`'s policy on its own environment, seeds `first..first + n`.
pub fn rollout_states(
    ck: &Checkpoint,
    path: &Path,
    first: u64,
    n: u32,
) -> anyhow::Result<Vec<Vec<f32>>> {
    let cfg = TrainConfig::of_checkpoint(ck, path)?;
    let policy =
        Policy::from_checkpoint(ck).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let seeds: Vec<u64> = (first..first + u64::from(n)).collect();
    with_env(
        cfg.env,
        &cfg.sim,
        Rollouts {
            policy: &policy,
            seeds: &seeds,
        },
    )
}

/// Quantises `path` with rollout calibration; returns the source and the measurements (nothing
/// is written).
pub fn export_source(
    path: &Path,
    format: QFormat,
    episodes: u32,
) -> anyhow::Result<(String, Quantized, ExportReport)> {
    let bytes =
        epersist_checkpoint::atomic::read_bounded(path, epersist_checkpoint::atomic::MAX_READ)
            .with_context(|| format!("cannot read {}", path.display()))?;
    let ck = epersist_config::upgrade::upgrade(Checkpoint::from_bytes(&bytes, path)?)
        .with_context(|| format!("{}", path.display()))?;
    // A robot policy runs in the firmware's loop: its contract must be one the chip runs.
    let contract = match ck.meta.loop_config {
        Some(_) => Some(loop_of(&ck).with_context(|| format!("{}", path.display()))?),
        None => None,
    };
    let calib = rollout_states(&ck, path, EXPORT_SEED_OFFSET, episodes)?;
    let held_out = rollout_states(
        &ck,
        path,
        EXPORT_SEED_OFFSET + u64::from(episodes),
        episodes,
    )?;
    let q = quantize(&ck, format, Some(&calib)).with_context(|| format!("{}", path.display()))?;
    let policy =
        Policy::from_checkpoint(&ck).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let check = ExportCheck::measure(&q, &policy, &held_out);
    let ranges = format!(
        "{} rollout states of {episodes} episodes (seeds from {EXPORT_SEED_OFFSET})",
        calib.len()
    );
    let source = match &contract {
        Some(c) => firmware_source(&q, c, fnv1a64(&bytes), &ranges, &check.record(format)),
        None => policy_source(
            &q,
            &format!(
                "`{}` checkpoint with FNV-1a-64 {:016x}; ranges from {ranges}",
                ck.meta.env.name,
                fnv1a64(&bytes)
            ),
            &check.record(format),
        ),
    };
    let report = ExportReport {
        out: String::new(),
        format,
        check,
        flash_bytes: q.flash_bytes(),
        ram_bytes: q.ram_bytes(),
        macs: q.macs(),
        loop_config: contract,
    };
    Ok((source, q, report))
}

pub use epersist_export::check::ERROR_TARGET;

/// Runs `epersist export`; refuses, writing nothing, an export whose error exceeds
/// [`ERROR_TARGET`].
pub fn export(args: &ExportArgs) -> anyhow::Result<ExportReport> {
    let out = args.out.clone().unwrap_or_else(|| {
        let stem = args
            .checkpoint
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "policy".into());
        args.checkpoint
            .with_file_name(format!("{stem}.{}.rs", args.format.name()))
    });
    if same_file(&out, &args.checkpoint) {
        bail!(
            "--out {} is the checkpoint being exported: it would be overwritten; choose another --out",
            out.display()
        );
    }
    check_replaceable(&out)?;
    let (source, _, mut report) = export_source(&args.checkpoint, args.format, args.episodes)?;
    if let Some(why) = report.check.failure(args.format) {
        bail!(
            "{}: {why}; nothing written (a weight or normaliser value too large for the format?{})",
            args.checkpoint.display(),
            if args.format == QFormat::Q7 {
                " try --format q15"
            } else {
                ""
            }
        );
    }
    crate::cmd::write_own_output(&out, source.as_bytes(), "epersist export", WHAT, is_export)?;
    report.out = out.display().to_string();
    println!(
        "exported {} as {}: {}",
        args.checkpoint.display(),
        report.format.name(),
        report.out
    );
    let check = &report.check;
    match check.argmax {
        Some(a) => println!(
            "choices vs float on {} rollout states: the same on {:.3} %, {} clear disagreements",
            a.states,
            100.0 * a.agreement,
            a.clear_disagreements
        ),
        None => println!(
            "action error vs float on {} rollout states: max {:.3} %, mean {:.4} % of the action range",
            check.states,
            100.0 * check.max_abs_error_frac,
            100.0 * check.mean_abs_error_frac
        ),
    }
    println!(
        "flash {} bytes, RAM {} bytes per inference, {} MACs per inference",
        report.flash_bytes, report.ram_bytes, report.macs
    );
    if args.report {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report)
}

/// What `epersist export` writes, as its refusals name it.
const WHAT: &str = "policy source";

/// Whether a file's first line is the marker every export starts with.
fn is_export(first_line: &str) -> bool {
    first_line.starts_with(epersist_export::embed::MARKER)
}

/// Refuses an `--out` that holds anything but an earlier export (re-exporting into the
/// firmware's policy file is the common case; a checkpoint or summary there is not).
fn check_replaceable(out: &Path) -> anyhow::Result<()> {
    crate::cmd::check_replaceable(out, "epersist export", WHAT, is_export).map(drop)
}

/// Whether `a` and `b` name the same existing file (through links and relative paths).
pub fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}
