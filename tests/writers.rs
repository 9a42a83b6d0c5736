//! End-to-end (issue 42): one writer per output folder, and a command that hits a file-size
//! limit fails with the write's own error, leaving no temporary folder.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{arg as s, assert_clear_error, llarva, ok, text};

/// Every entry under `dir` whose name holds `.tmp-` (a file or dataset being written) or ends
/// in `.partial` (a checkpoint being staged).
fn temporaries(dir: &Path) -> Vec<String> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.contains(".tmp-") || name.ends_with(".partial") {
            found.push(entry.path().display().to_string());
        }
        if entry.path().is_dir() {
            found.extend(temporaries(&entry.path()));
        }
    }
    found
}

/// A child process killed (and waited for) when the test ends, however it ends.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Two `demos` runs on one `--out` left an `annotations.json` that silently dropped the other
/// run's records: the second is refused, naming the first one's pid.
#[test]
fn a_second_demos_run_on_one_out_folder_is_refused_naming_the_first_ones_pid() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let demos = |task: &'static str, episodes: &'static str| {
        let args = ["demos", "--image-size", "16", "--out", s(&out)];
        [&args[..], &["--task", task, "--episodes", episodes]].concat()
    };
    let first = KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_llarva"))
            .args(demos("all", "1000"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let lock = llarva_nn::OutLock::path_for(&out);
    let pid = first.0.id().to_string();
    let start = Instant::now();
    while std::fs::read_to_string(&lock).map_or(true, |t| t.trim() != pid) {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no lock after 60 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let second = llarva(&demos("reach_target", "1"));
    drop(first);
    assert_clear_error(&second, &format!("pid {pid}"));
    assert_clear_error(&second, &out.display().to_string());
    // The holder gone (killed), the folder is free again.
    let run = llarva(&demos("reach_target", "1"));
    assert!(run.status.success(), "{}", text(&run.stderr));
}

/// Every command that writes an output folder takes its lock before any work: with the lock
/// held (here by the test itself), each is refused naming the holder's pid.
#[test]
fn every_writer_of_an_output_folder_is_refused_while_another_holds_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let _held = llarva_nn::OutLock::acquire(&out).unwrap();
    let data = dir.path().join("data.json");
    std::fs::write(&data, "[]").unwrap();
    let lerobot = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../llarva-lerobot/tests/fixtures/lerobot-0.4.4/image"
    );
    let base = dir.path().join("base");
    common::write_micro_model(&base, 32, 1);
    let o = s(&out);
    let commands: Vec<Vec<&str>> = vec![
        vec![
            "demos",
            "--task",
            "reach_target",
            "--episodes",
            "1",
            "--out",
            o,
        ],
        vec!["pretrain", "--data", s(&data), "--out", o],
        vec![
            "fine-tune",
            "--base",
            s(&base),
            "--data",
            s(&data),
            "--out",
            o,
        ],
        vec!["image-bc", "--data", s(&data), "--out", o],
        vec!["train-keyframes", "--task", "reach_target", "--out", o],
        vec!["data", "import", "lerobot", lerobot, "--out", o],
        vec![
            "eval",
            "--sim",
            "--policy",
            "expert",
            "--task",
            "reach_target",
            "--episodes",
            "1",
            "--seeds",
            "1",
            "--save-episodes",
            o,
        ],
    ];
    let pid = format!("pid {}", std::process::id());
    for args in commands {
        let run = llarva(&args);
        eprintln!("{}", args.join(" "));
        assert_clear_error(&run, &pid);
    }
}

/// Under a file-size limit a command died silently of SIGXFSZ (exit status 153 in a shell)
/// and a failed `demos` left its episode's `.tmp-PID/` folder: now the write's own error is
/// the command's, and the temporary folder is removed.
#[cfg(unix)]
#[test]
fn a_file_size_limit_is_the_writes_own_error_and_leaves_no_temporary_folder() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let run = under_a_file_size_limit(
        2,
        &["demos", "--task", "reach_target", "--episodes", "1"],
        &["--image-size", "128", "--out", s(&out)],
    );
    assert_clear_error(&run, "File too large");
    assert_eq!(temporaries(dir.path()), Vec::<String>::new());
}

/// `llarva` run with `ulimit -f blocks` (512-byte blocks in `sh`), checked not to have died of
/// a signal.
#[cfg(unix)]
fn under_a_file_size_limit(blocks: u32, args: &[&str], more: &[&str]) -> std::process::Output {
    use std::os::unix::process::ExitStatusExt;
    let run = Command::new("sh")
        .args(["-c", &format!("ulimit -f {blocks} && exec \"$0\" \"$@\"")])
        .arg(env!("CARGO_BIN_EXE_llarva"))
        .args(args)
        .args(more)
        .output()
        .unwrap();
    assert_eq!(
        run.status.signal(),
        None,
        "{args:?} killed by a signal: {:?}",
        run.status
    );
    run
}

/// The other writers under a file-size limit: a LeRobot dataset (`demos --format lerobot`),
/// and the checkpoints of `pretrain` and `train-keyframes`, whose staging folder
/// (`.last.partial`) a failed write used to leave behind. The limit (750 KB) lets the demos,
/// the logs and a micro model's weights through and stops the checkpoint's optimizer moments.
#[cfg(unix)]
#[test]
fn a_failed_dataset_or_checkpoint_write_leaves_no_temporary_folder() {
    let dir = tempfile::tempdir().unwrap();
    let lerobot = dir.path().join("lerobot");
    let run = under_a_file_size_limit(
        2,
        &["demos", "--task", "reach_target", "--episodes", "1"],
        &["--format", "lerobot", "--out", s(&lerobot)],
    );
    assert_clear_error(&run, "File too large");
    assert!(!lerobot.exists(), "a failed dataset was left in place");
    assert_eq!(temporaries(dir.path()), Vec::<String>::new());

    let demos = dir.path().join("demos");
    ok(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--image-size",
        "32",
        "--out",
        s(&demos),
    ]);
    let runs = dir.path().join("runs");
    let base = runs.join("base");
    let data = demos.join("annotations.json");
    let run = under_a_file_size_limit(
        1500,
        &["pretrain", "--data", s(&data), "--config", "micro"],
        &[
            "--max-steps",
            "4",
            "--batch-size",
            "4",
            "--checkpoint-every",
            "2",
            "--out",
            s(&base),
        ],
    );
    assert_clear_error(&run, "File too large");
    let keyframes = runs.join("keyframes");
    let run = under_a_file_size_limit(
        1500,
        &["train-keyframes", "--task", "reach_target"],
        &[
            "--keyframes-per-task",
            "6",
            "--steps",
            "4",
            "--batch-size",
            "2",
            "--checkpoint-every",
            "2",
            "--out",
            s(&keyframes),
        ],
    );
    // Its progress lines come first on stderr; the error is the last line.
    let stderr = text(&run.stderr);
    assert_ne!(run.status.code(), Some(0));
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("error: cannot write the checkpoint") && last.contains("File too large"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(temporaries(&runs), Vec::<String>::new());
}
