//! The measurements of `llarva bench` that join more than one library: the simulator with
//! MuJoCo beside it ([`sim_report`], `llarva bench --sim`) and, with this crate's `bench`
//! feature, the training step of every model the project trains with its PyTorch peer beside
//! it (`train`, `llarva bench --train`). [`peers`] finds, runs and reads a peer script.
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use llarva_sim::bench::{run_bench, BenchSettings, MujocoFigure, SimBenchReport};

pub mod peers;
#[cfg(feature = "bench")]
pub mod train;
#[cfg(feature = "bench")]
mod train_table;

/// A progress reporter for a benchmark: each line to stderr behind the seconds since it was
/// made (`[ 12.3 s] what`).
pub fn progress_to_stderr() -> impl FnMut(&str) {
    let started = Instant::now();
    move |what: &str| eprintln!("[{:>5.1} s] {what}", started.elapsed().as_secs_f64())
}

/// `llarva bench --sim`: the simulator's figures ([`run_bench`], [`BenchSettings::quick`]
/// with `quick`) and, where `mujoco` names a Python and the peer script
/// (`../shared/bench/mujoco_panda_speed.py`), MuJoCo's rate measured right after.
///
/// # Errors
/// When a measurement fails, or the peer cannot be run or prints no rate (naming it).
pub fn sim_report(
    quick: bool,
    mujoco: Option<(&Path, &Path)>,
    progress: &mut dyn FnMut(&str),
) -> anyhow::Result<SimBenchReport> {
    let settings = if quick {
        BenchSettings::quick()
    } else {
        BenchSettings::default()
    };
    let sim = run_bench(&settings, &mut *progress).context("the simulator benchmark failed")?;
    let mujoco = match mujoco {
        Some((python, script)) => {
            progress(&format!(
                "MuJoCo: {} {}",
                python.display(),
                script.display()
            ));
            Some(MujocoFigure::measure(python, script, &sim)?)
        }
        None => None,
    };
    Ok(SimBenchReport { sim, mujoco })
}
