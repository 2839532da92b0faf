//! `exo-sim generate --out DIR --seed N --split train|val|test|course [--subjects N]
//! [--duration SECS] [--faults] [--gzip]`
//! `exo-sim fleet --server ADDR[,ADDR...] --devices N --duration SECS [--model NAME] [--course]
//! [--realtime | --max-speed] [--replay DIR] [--faults] [--hold-s SECS] [--json FILE]`
//! (several `--server` boxes: each device streams to its home box and fails over to the next;
//! the report then adds the fail-over figures)

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use exo_sim::{GenerateConfig, Split, generate_split};

#[derive(Parser, Debug)]
#[command(
    name = "exo-sim",
    version,
    about = "Synthetic ankle-exoskeleton sensor data"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Write one split as an exogate dataset directory.
    Generate {
        /// Output directory (created; existing trial files of the same names are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Seed: the same seed and options give byte-identical output.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// train | val | test | course
        #[arg(long, default_value = "train")]
        split: String,
        /// Number of subjects (default: 9 for train, 3 otherwise).
        #[arg(long)]
        subjects: Option<usize>,
        /// Seconds per activity (default 20; the course's station durations scale with it).
        #[arg(long)]
        duration: Option<f64>,
        /// Inject sensor faults (one per trial, cycling through all kinds).
        #[arg(long)]
        faults: bool,
        /// Write trial files gzip-compressed (`.csv.gz`).
        #[arg(long)]
        gzip: bool,
    },
    /// Stream a fleet of virtual exoskeletons to a gate server and report the online evaluation.
    Fleet(Box<exo_sim::fleet::FleetArgs>),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Fleet(a) => exo_sim::fleet::main(&a)?,
        Cmd::Generate {
            out,
            seed,
            split,
            subjects,
            duration,
            faults,
            gzip,
        } => {
            let Some(split) = Split::parse(&split) else {
                bail!("unknown split `{split}`: expected train, val, test or course");
            };
            if let Some(d) = duration
                && !(d.is_finite() && d > 0.0)
            {
                bail!("--duration must be a positive number of seconds");
            }
            let cfg = GenerateConfig {
                out: out.clone(),
                seed,
                split,
                subjects,
                duration_s: duration,
                faults,
                gzip,
            };
            let t0 = Instant::now();
            let r =
                generate_split(&cfg).with_context(|| format!("generating {}", out.display()))?;
            let secs = t0.elapsed().as_secs_f64();
            println!(
                "{}: split {} seed {}: {} subjects, {} trials, {} samples ({:.1} % OOD) in {:.2} s",
                out.display(),
                split.name(),
                seed,
                r.subjects.len(),
                r.trials,
                r.samples,
                100.0 * r.ood_samples as f64 / r.samples.max(1) as f64,
                secs
            );
        }
    }
    Ok(())
}
