//! `chaos`: the chaos run of `ubrl_tests::chaos` from the command line (`deploy/chaos.sh` runs it):
//! the faults as they happen on stderr, the table, and one JSON line last on stdout.

use anyhow::{bail, Result};
use clap::Parser;
use ubrl_tests::chaos::{self, ChaosOptions};

#[derive(Parser)]
#[command(name = "chaos", about = "One distributed run under seeded random faults, audited")]
struct Cli {
    /// Seeds the fault schedule (which process, which signal, when) and the run.
    #[arg(long)]
    seed: u64,
    /// Frame budget of the run.
    #[arg(long, default_value_t = 12_000)]
    frames: u64,
    /// Faults to inject (default: one per 1,000 frames, at least 10).
    #[arg(long)]
    faults: Option<usize>,
    /// A stage every this many frames.
    #[arg(long, default_value_t = 1_000)]
    stage_every: u64,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let o = ChaosOptions {
        seed: cli.seed,
        frames: cli.frames,
        faults: cli.faults.unwrap_or((cli.frames / 1_000).max(10) as usize),
        stage_every: cli.stage_every,
        verbose: true,
    };
    o.validate().map_err(anyhow::Error::msg)?;
    let r = chaos::run(&o).map_err(anyhow::Error::msg)?;
    eprint!("{}", chaos::table(&r));
    let verdict = r.check(o.frames);
    println!("{}", chaos::json_line(&r));
    if let Err(why) = verdict {
        bail!("the chaos run broke a promise: {why}");
    }
    Ok(())
}
