//! End-to-end: `llarva data check` on the release's formats and on a file with planted faults.

mod common;

use std::path::PathBuf;
use std::process::Output;

use common::llarva;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../llarva-prompt/tests/data")
        .join(name)
}

fn stdout(output: &Output) -> String {
    common::text(&output.stdout)
}

#[test]
fn release_formats_are_all_ok() {
    for name in [
        "rlbench_finetune.json",
        "rlbench_eval_questions.json",
        "oxe_with_trace.json",
        "paper_template.json",
    ] {
        let path = fixture(name);
        let output = llarva(&["data", "check", path.to_str().unwrap()]);
        assert!(output.status.success(), "{name}: {}", stdout(&output));
        assert_eq!(stdout(&output), "2 ok, 0 failed\n", "{name}");
    }
}

#[test]
fn broken_records_are_reported_exactly() {
    let path = fixture("broken.json");
    let output = llarva(&["data", "check", path.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let text = stdout(&output);
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("3 ok, 5 failed"));
    let failures: Vec<&str> = lines.collect();
    assert_eq!(failures.len(), 5, "{text}");
    for (line, prefix) in failures.iter().zip([
        "#1 id garbage-1 ",
        "#3 id count-3 ",
        "#4 id shape-4 ",
        "#5 id history-5 ",
        "#7 id nan-7 ",
    ]) {
        assert!(line.starts_with(prefix), "{line}");
        assert!(line.contains("(file byte "), "{line}");
    }
    assert!(failures[0].contains("does not parse at byte 0"));
}

#[test]
fn json_report_is_machine_readable() {
    let path = fixture("broken.json");
    let output = llarva(&["data", "check", "--json", path.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["records"], 8);
    assert_eq!(report["ok"], 3);
    assert_eq!(report["failed"], 5);
    let failures = report["failures"].as_array().unwrap();
    let indices: Vec<u64> = failures
        .iter()
        .map(|f| f["index"].as_u64().unwrap())
        .collect();
    assert_eq!(indices, [1, 3, 4, 5, 7]);
    assert_eq!(failures[0]["id"], "garbage-1");
    assert_eq!(failures[0]["offset"], 0);
    assert!(failures[0]["file_offset"].as_u64().unwrap() > 0);
}

#[test]
fn json_lines_files_are_checked_too() {
    let dir = tempfile::tempdir().unwrap();
    let array: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(fixture("paper_template.json")).unwrap())
            .unwrap();
    let mut lines: Vec<String> = array.iter().map(|r| r.to_string()).collect();
    lines.insert(1, "{\"id\": 9, \"conversations\": [".into());
    let path = dir.path().join("mixed.jsonl");
    std::fs::write(&path, lines.join("\n")).unwrap();
    let output = llarva(&["data", "check", path.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(1));
    let text = stdout(&output);
    assert!(text.starts_with("2 ok, 1 failed\n#1 id 9 "), "{text}");
}

#[test]
fn unreadable_files_are_one_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.json");
    let output = llarva(&["data", "check", missing.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.starts_with("error: "), "{stderr}");
    assert!(stderr.contains("missing.json"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let not_json = dir.path().join("notes.json");
    std::fs::write(&not_json, "[this is not json").unwrap();
    let output = llarva(&["data", "check", not_json.to_str().unwrap()]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("notes.json") && stderr.contains("not a JSON array"),
        "{stderr}"
    );
}

#[test]
fn image_root_checks_that_images_exist() {
    let dir = tempfile::tempdir().unwrap();
    let path = fixture("rlbench_finetune.json");
    let output = llarva(&[
        "data",
        "check",
        path.to_str().unwrap(),
        "--image-root",
        dir.path().to_str().unwrap(),
    ]);
    assert_eq!(output.status.code(), Some(1));
    let text = stdout(&output);
    assert!(text.starts_with("0 ok, 2 failed\n"), "{text}");
    assert!(text.contains("cannot be opened under"), "{text}");
}

#[test]
fn an_empty_file_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    for (name, bytes) in [
        ("empty.json", &b""[..]),
        ("bom.json", &b"\xef\xbb\xbf\n"[..]),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap_or_else(|e| panic!("{e}"));
        let output = llarva(&["data", "check", path.to_str().unwrap_or_default()]);
        assert_eq!(output.status.code(), Some(2), "{name}: {}", stdout(&output));
        let err = common::text(&output.stderr);
        assert!(err.contains(name) && err.contains("empty"), "{name}: {err}");
    }
}

/// Image paths of a hostile annotation file stay inside the image root in every command
/// that reads one: `data check` reports each record, `pretrain` and `image-bc` refuse.
#[test]
fn image_paths_cannot_leave_the_image_root() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let made = llarva(&[
        "demos",
        "--task",
        "reach_target",
        "--episodes",
        "1",
        "--image-size",
        "32",
        "--out",
        common::arg(&demos),
    ]);
    assert!(made.status.success(), "{}", common::text(&made.stderr));
    // A real image outside the root, reachable by `..`, by its absolute path and by symlinks.
    let good = "episodes/reach_target/000000/front_rgb/000000.png";
    let outside = dir.path().join("outside.png");
    std::fs::copy(demos.join(good), &outside).unwrap();
    std::os::unix::fs::symlink(&outside, demos.join("link.png")).unwrap();
    std::os::unix::fs::symlink(dir.path(), demos.join("up")).unwrap();
    let text = std::fs::read_to_string(demos.join("annotations.json")).unwrap();
    let records: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    let hostile = [
        "../outside.png".to_string(),
        outside.to_str().unwrap().to_string(),
        "link.png".to_string(),
        "up/outside.png".to_string(),
        "episodes\\reach_target\\000000\\front_rgb\\000000.png".to_string(),
        format!("/{good}"),
    ];
    let evil: Vec<serde_json::Value> = hostile
        .iter()
        .map(|image| {
            let mut r = records[0].clone();
            r["image"] = image.clone().into();
            r
        })
        .collect();
    let file = demos.join("evil.json");
    std::fs::write(&file, serde_json::to_vec(&evil).unwrap()).unwrap();

    let check = llarva(&[
        "data",
        "check",
        common::arg(&file),
        "--image-root",
        common::arg(&demos),
    ]);
    assert_eq!(check.status.code(), Some(1));
    let report = stdout(&check);
    // The last one, with a leading `/`, is the root's own frame: the one record that is ok.
    assert!(report.starts_with("1 ok, 5 failed\n"), "{report}");
    for needle in [
        "`..` segment",
        "cannot be opened under",
        "through a symlink",
        "backslash",
    ] {
        assert!(report.contains(needle), "{needle:?} not in {report}");
    }

    // Training reads the same file the same way: it refuses, naming the record and the rule.
    let evil_one = demos.join("evil_one.json");
    std::fs::write(&evil_one, serde_json::to_vec(&evil[..1]).unwrap()).unwrap();
    for command in ["pretrain", "image-bc"] {
        let out = dir.path().join(command);
        let run = llarva(&[
            command,
            "--data",
            common::arg(&evil_one),
            "--out",
            common::arg(&out),
            "--config",
            "micro",
            "--max-steps",
            "1",
        ]);
        common::assert_clear_error(&run, "`..` segment");
    }
}

fn lerobot(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../llarva-lerobot/tests/fixtures")
        .join(name)
}

/// The LeRobot fixtures check as records and import into a records folder that `data check`
/// accepts with every image decoded; the video-mode one too where the `ffmpeg` binary is, and
/// where it is not, it is one clear error saying what to install.
#[test]
fn lerobot_datasets_check_and_import_as_records() {
    let dir = tempfile::tempdir().unwrap();
    let ffmpeg =
        std::process::Command::new(std::env::var("LLARVA_FFMPEG").unwrap_or("ffmpeg".into()))
            .arg("-version")
            .output()
            .is_ok_and(|o| o.status.success());
    let mut names = vec!["lerobot-0.4.4/image", "lerobot-0.3.3/image"];
    if ffmpeg {
        names.push("lerobot-0.4.4/video");
    }
    for (i, name) in names.into_iter().enumerate() {
        let dataset = lerobot(name);
        let check = llarva(&["data", "check", common::arg(&dataset)]);
        assert!(
            check.status.success(),
            "{name}: {}",
            common::text(&check.stderr)
        );
        assert_eq!(stdout(&check), "60 ok, 0 failed\n", "{name}");

        let out = dir.path().join(format!("records-{i}"));
        let import = llarva(&[
            "data",
            "import",
            "lerobot",
            common::arg(&dataset),
            "--out",
            common::arg(&out),
            "--robot",
            "Franka",
        ]);
        assert!(
            import.status.success(),
            "{name}: {}",
            common::text(&import.stderr)
        );
        assert!(
            stdout(&import).starts_with("60 records from 3 episodes"),
            "{name}"
        );
        let annotations = out.join("annotations.json");
        let check = llarva(&[
            "data",
            "check",
            common::arg(&annotations),
            "--image-root",
            common::arg(&out),
        ]);
        assert!(check.status.success(), "{name}: {}", stdout(&check));
        assert_eq!(stdout(&check), "60 ok, 0 failed\n", "{name}");

        // The same import again: the output is taken, nothing is overwritten.
        let again = llarva(&[
            "data",
            "import",
            "lerobot",
            common::arg(&dataset),
            "--out",
            common::arg(&out),
        ]);
        common::assert_clear_error(&again, "not empty");
    }
    if ffmpeg {
        return;
    }
    let video = lerobot("lerobot-0.4.4/video");
    // Each episode is one failure, saying what to install.
    let check = llarva(&["data", "check", common::arg(&video)]);
    assert_eq!(check.status.code(), Some(1));
    assert!(
        stdout(&check).starts_with("0 ok, 3 failed\n"),
        "{}",
        stdout(&check)
    );
    assert!(
        stdout(&check).contains("install ffmpeg"),
        "{}",
        stdout(&check)
    );
    let out = dir.path().join("video-records");
    common::assert_clear_error(
        &llarva(&[
            "data",
            "import",
            "lerobot",
            common::arg(&video),
            "--out",
            common::arg(&out),
        ]),
        "install ffmpeg",
    );
    assert!(!out.exists());
}
