//! End-to-end: `llarva demos` writes a dataset that `llarva data check` accepts, and
//! `llarva eval --sim` reports success rates that shards merge back into.

#![allow(clippy::unwrap_used)]

mod common;

use common::{arg as path, llarva, text};

#[test]
fn demos_write_a_dataset_that_checks_clean() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let run = llarva(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--image-size",
        "64",
        "--json",
        "--out",
        path(&out),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(summary["episodes_kept"], 2);
    let records = summary["records"].as_u64().unwrap();
    assert!(records > 10, "{summary}");

    let annotations = out.join("annotations.json");
    let check = llarva(&[
        "data",
        "check",
        path(&annotations),
        "--image-root",
        path(&out),
    ]);
    assert!(check.status.success(), "{}", text(&check.stdout));
    assert_eq!(text(&check.stdout), format!("{records} ok, 0 failed\n"));

    // Every record asks for the trace and answers with one, inside the 64-pixel image.
    let samples = llarva_prompt::read_dataset(&annotations).unwrap();
    for sample in samples {
        let sample = sample.unwrap();
        assert_eq!(sample.instruction.history.len(), 5);
        assert!(sample.instruction.ask_trace);
        let response = sample.response.unwrap();
        let size = llarva_prompt::ImageSize {
            width: 64,
            height: 64,
        };
        response.check(&sample.instruction, Some(size)).unwrap();
        assert_eq!(response.actions[0].len(), 8);
    }
}

#[test]
fn eval_reports_success_and_shards_merge() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole.json");
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "expert",
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--json",
        path(&whole),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let table = text(&run.stdout);
    assert!(table.contains("reach_target"), "{table}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&whole).unwrap()).unwrap();
    assert_eq!(report["runs"].as_array().unwrap().len(), 4);
    let row = &report["summary"][0];
    assert_eq!(row["task"], "reach_target");
    assert_eq!(row["episodes"], 4);
    assert_eq!(row["success_mean_pct"], 100.0);

    let mut shards = Vec::new();
    for i in 0..2 {
        let shard = dir.path().join(format!("shard{i}.json"));
        let run = llarva(&[
            "eval",
            "--sim",
            "--policy",
            "expert",
            "--task",
            "reach_target",
            "--episodes",
            "2",
            "--seeds",
            "2",
            "--shard",
            &format!("{i}/2"),
            "--json",
            path(&shard),
        ]);
        assert!(run.status.success(), "{}", text(&run.stderr));
        shards.push(shard);
    }
    let merged = llarva(&[
        "report",
        "merge",
        path(&shards[0]),
        path(&shards[1]),
        "--json",
    ]);
    assert!(merged.status.success(), "{}", text(&merged.stderr));
    let merged: serde_json::Value = serde_json::from_slice(&merged.stdout).unwrap();
    assert_eq!(merged["runs"].as_array().unwrap().len(), 4);
    assert_eq!(merged["summary"][0]["success_mean_pct"], 100.0);
    assert_eq!(
        merged["summary"][0]["per_seed_pct"],
        report["summary"][0]["per_seed_pct"]
    );

    // The same shard twice is an error, not a silently doubled count.
    let twice = llarva(&["report", "merge", path(&shards[0]), path(&shards[0])]);
    assert_eq!(twice.status.code(), Some(2));
    assert!(
        text(&twice.stderr).contains("given twice"),
        "{}",
        text(&twice.stderr)
    );

    // One shard of two is not the grid, unless a partial merge is asked for, which says so.
    let one = llarva(&["report", "merge", path(&shards[0])]);
    assert_eq!(one.status.code(), Some(2));
    assert!(
        text(&one.stderr).contains("2 of the grid's 4 episodes"),
        "{}",
        text(&one.stderr)
    );
    let partial = llarva(&["report", "merge", path(&shards[0]), "--allow-partial"]);
    assert!(partial.status.success(), "{}", text(&partial.stderr));
    assert!(text(&partial.stdout).contains("PARTIAL: 2 of 4 episodes"));

    // The merged report reads back and merges again.
    let again = dir.path().join("merged.json");
    let written = llarva(&[
        "report",
        "merge",
        path(&shards[0]),
        path(&shards[1]),
        "--json",
        path(&again),
    ]);
    assert!(written.status.success(), "{}", text(&written.stderr));
    let reread = llarva(&["report", "merge", path(&again)]);
    assert!(reread.status.success(), "{}", text(&reread.stderr));
}

#[test]
fn first_seed_moves_the_evaluation_scenes() {
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "random",
        "--task",
        "reach_target",
        "--episodes",
        "2",
        "--seeds",
        "2",
        "--max-steps",
        "2",
        "--first-seed",
        "5",
        "--json",
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["first_seed"], 5);
    let seeds: Vec<u64> = report["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [5, 6, 10_005, 10_006]);
}

#[test]
fn bad_arguments_are_one_clear_error() {
    let run = llarva(&[
        "eval",
        "--sim",
        "--task",
        "fly_to_the_moon",
        "--episodes",
        "1",
    ]);
    assert_eq!(run.status.code(), Some(2));
    let stderr = text(&run.stderr);
    assert!(stderr.contains("fly_to_the_moon"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let run = llarva(&["eval", "--sim", "--shard", "3/2", "--episodes", "1"]);
    assert_eq!(run.status.code(), Some(2));
    assert!(text(&run.stderr).contains("--shard"));

    let run = llarva(&["eval", "--task", "reach_target"]);
    assert_eq!(run.status.code(), Some(2));
    assert!(text(&run.stderr).contains("--sim"));
}

#[test]
fn keyframe_demos_write_one_record_per_keyframe_and_the_probe_measures_a_policy() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let run = llarva(&[
        "demos",
        "--task",
        "pick_and_lift",
        "--control",
        "keyframe",
        "--episodes",
        "1",
        "--image-size",
        "64",
        "--json",
        "--out",
        path(&out),
    ]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    // The expert picks and lifts in 5 keyframes: 5 records, each answering with the next
    // keyframe (position, roll, pitch, yaw, gripper) and the gripper pose as the state.
    let samples = llarva_prompt::read_dataset(out.join("annotations.json")).unwrap();
    let samples: Vec<_> = samples.into_iter().map(|s| s.unwrap()).collect();
    assert_eq!(samples.len(), 5);
    for sample in &samples {
        assert_eq!(
            sample.instruction.control,
            llarva_prompt::ControlPhrase::EndEffectorKeyframe
        );
        assert!(sample.instruction.history.iter().all(|s| s.len() == 7));
        assert_eq!(sample.response.as_ref().unwrap().actions[0].len(), 7);
    }

    // The expert asked about its own keyframes is exact; the random policy is not.
    let probe = |policy: &str| {
        let run = llarva(&[
            "eval",
            "--sim",
            "--probe",
            "--control",
            "keyframe",
            "--policy",
            policy,
            "--task",
            "destack",
            "--episodes",
            "2",
            "--json",
        ]);
        assert!(run.status.success(), "{}", text(&run.stderr));
        let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
        report["summary"][0]["position_cm_p50"].as_f64().unwrap()
    };
    assert_eq!(probe("expert"), 0.0);
    assert!(probe("random") > 2.0);
    // Displaced, the expert (which follows its plan wherever the gripper is) is still exact,
    // and the report says how far the frames were displaced.
    let displaced = llarva(&[
        "eval",
        "--sim",
        "--probe",
        "--probe-displace",
        "2",
        "--control",
        "keyframe",
        "--policy",
        "expert",
        "--task",
        "destack",
        "--episodes",
        "1",
        "--json",
    ]);
    assert!(displaced.status.success(), "{}", text(&displaced.stderr));
    let report: serde_json::Value = serde_json::from_slice(&displaced.stdout).unwrap();
    assert_eq!(report["displace_m"].as_f64(), Some(0.02));
    assert_eq!(report["summary"][0]["position_cm_p50"].as_f64(), Some(0.0));
    // Without keyframe control the probe has nothing to ask.
    let per_tick = llarva(&["eval", "--sim", "--probe", "--policy", "expert"]);
    assert!(!per_tick.status.success());
    assert!(text(&per_tick.stderr).contains("--control keyframe"));
}

#[test]
fn bench_sim_reports_the_simulator_and_names_a_failing_peer() {
    let run = llarva(&["bench", "--sim", "--quick", "--json"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["physics"].as_array().unwrap().len(), 8, "{report}");
    for field in [
        "physics_steps_per_s_median",
        "render_shadows_per_s",
        "render_no_shadows_per_s",
        "control_with_render_per_s",
        "control_physics_only_per_s",
    ] {
        assert!(report[field].as_f64().unwrap() > 0.0, "{field}: {report}");
    }
    assert!(report["mujoco"].is_null());
    // The table says how to get the MuJoCo ratio.
    assert!(
        text(&run.stderr).contains("--mujoco"),
        "{}",
        text(&run.stderr)
    );

    // A peer script that prints no rate is a clear error naming it.
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("peer.py");
    std::fs::write(&script, "print('hello')\n").unwrap();
    let run = llarva(&["bench", "--sim", "--quick", "--mujoco", path(&script)]);
    assert!(!run.status.success());
    let err = text(&run.stderr);
    assert!(err.contains("peer.py") && err.contains("steps/s"), "{err}");
}

#[test]
fn bench_train_says_how_to_build_it_and_checks_its_flags() {
    // `--torch` and `--peers` only go with `--train` (and `--peers` with `--torch`), and
    // `--train` not with `--sim`: refused before anything runs, in any build.
    for args in [
        &["bench", "--torch", "python3"][..],
        &["bench", "--train", "--peers", "/tmp"],
        &["bench", "--train", "--sim"],
    ] {
        let run = llarva(args);
        assert!(!run.status.success(), "{args:?}");
    }
    // The default build has no training bench (it is behind the `bench` feature, as
    // `llarva bench` is): it says how to build one. llarva-bridge's `bench::train` tests run
    // the command's every step at tiny sizes with stand-in peers.
    if !cfg!(feature = "bench") {
        let run = llarva(&["bench", "--train", "--quick"]);
        assert!(!run.status.success());
        assert!(
            text(&run.stderr).contains("--features bench"),
            "{}",
            text(&run.stderr)
        );
    }
}

/// Issue 42: `eval --task reach_target,reach_target` counted its scenes twice. Refused since
/// `Task::parse_list` (commit 126d548), naming the task; this holds the command to it.
#[test]
fn an_eval_naming_a_task_twice_is_refused_naming_it() {
    let run = llarva(&[
        "eval",
        "--sim",
        "--policy",
        "expert",
        "--task",
        "reach_target,reach_target",
        "--episodes",
        "1",
        "--seeds",
        "1",
    ]);
    common::assert_clear_error(&run, "the task reach_target is named twice");
}

#[test]
fn demos_as_a_lerobot_dataset_hold_the_episodes_frames_and_actions() {
    let dir = tempfile::tempdir().unwrap();
    let demos = |format: &str, out: &std::path::Path| {
        let run = llarva(&[
            "demos",
            "--task",
            "reach_target",
            "--control",
            "keyframe",
            "--episodes",
            "2",
            "--image-size",
            "64",
            "--format",
            format,
            "--json",
            "--out",
            path(out),
        ]);
        assert!(run.status.success(), "{}", text(&run.stderr));
        serde_json::from_slice::<serde_json::Value>(&run.stdout).unwrap()
    };
    let (llava, lerobot) = (dir.path().join("llava"), dir.path().join("lerobot"));
    demos("llava", &llava);
    let summary = demos("lerobot", &lerobot);
    assert_eq!(summary["format"], "lerobot", "{summary}");
    assert_eq!(summary["annotations"], serde_json::Value::Null);

    let dataset = llarva_lerobot::Dataset::open(&lerobot).unwrap();
    assert_eq!(dataset.info().fps, 1.0);
    assert_eq!(dataset.episodes().len(), 2);
    let mut frames_written = 0;
    for (e, episode) in dataset.episodes().iter().enumerate() {
        let folder = llava.join(format!("episodes/reach_target/{e:06}"));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(folder.join("episode.json")).unwrap())
                .unwrap();
        assert_eq!(episode.task(), json["descriptions"][0].as_str().unwrap());
        let steps = json["steps"].as_array().unwrap();
        let frames = dataset
            .read_episode(e, Some("observation.images.front"))
            .unwrap();
        // One frame per action: the last state, which no action follows, is left out.
        assert_eq!(frames.len(), steps.len() - 1);
        for (t, frame) in frames.iter().enumerate() {
            let action: Vec<f32> = serde_json::from_value(steps[t]["action"].clone()).unwrap();
            let written: Vec<f32> = frame.action.iter().map(|&v| v as f32).collect();
            assert_eq!(written, action, "episode {e} frame {t}");
            // In keyframe control the state is the gripper's pose: its position first.
            let tcp: Vec<f32> = serde_json::from_value(steps[t]["tcp_position_m"].clone()).unwrap();
            let state: Vec<f32> = frame.state.iter().map(|&v| v as f32).collect();
            let off = state
                .iter()
                .zip(&tcp)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                off < 1e-6,
                "episode {e} frame {t}: {state:?} against {tcp:?}"
            );
            let png = image::open(folder.join(format!("front_rgb/{t:06}.png"))).unwrap();
            let image = frame.image.as_ref().unwrap().decode_rgb(8192).unwrap();
            assert_eq!(image, png.to_rgb8(), "episode {e} frame {t}");
        }
        frames_written += frames.len();
    }
    assert_eq!(summary["frames"], frames_written);

    // The dataset is training data as `--data` spells it.
    let check = llarva(&[
        "data",
        "check",
        &format!(
            "lerobot:{}#control=end-effector keyframe",
            lerobot.display()
        ),
    ]);
    assert!(
        check.status.success(),
        "{}{}",
        text(&check.stdout),
        text(&check.stderr)
    );
    assert_eq!(
        text(&check.stdout),
        format!("{frames_written} ok, 0 failed\n")
    );

    // A second run on the same folder is refused, and the dataset kept.
    let again = llarva(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--format",
        "lerobot",
        "--out",
        path(&lerobot),
    ]);
    assert!(!again.status.success());
    assert!(
        text(&again.stderr).contains("already holds files"),
        "{}",
        text(&again.stderr)
    );
    assert_eq!(
        llarva_lerobot::Dataset::open(&lerobot)
            .unwrap()
            .episodes()
            .len(),
        2
    );
}
