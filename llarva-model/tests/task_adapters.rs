//! One adapter per task (`--adapter by-task`): a model folder's adapters each answer the task
//! phrases they were trained on, the closest template for an unseen phrase, and the bare base
//! answers what no adapter comes close to.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use llarva_model::{
    AdapterChoice, ModelFolder, PromptSpec, TaskAdapters, BY_TASK, DEFAULT_ADAPTER_FILE,
};
use llarva_prompt::ControlPhrase;

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-tiny")
}

/// The shipped base, with copies of its LoRA adapter as `adapters/<name>`, each recording
/// `tasks` as the phrases it was trained on.
fn folder_with(adapters: &[(&str, &[&str], usize)]) -> (tempfile::TempDir, PathBuf) {
    let root = tempfile::tempdir().unwrap();
    let model = root.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    // The base's files (not its adapters, nor its default-adapter file).
    for entry in std::fs::read_dir(shipped()).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() && !path.ends_with(DEFAULT_ADAPTER_FILE) {
            std::fs::copy(&path, model.join(path.file_name().unwrap())).unwrap();
        }
    }
    let source = shipped().join("adapters/rlbench");
    for (name, tasks, history) in adapters {
        let dir = model.join("adapters").join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for file in [
            "adapter_config.json",
            "adapter_model.safetensors",
            "normalization.json",
        ] {
            std::fs::copy(source.join(file), dir.join(file)).unwrap();
        }
        let mut spec = PromptSpec::read(&source).unwrap().unwrap();
        spec.history = *history;
        spec.tasks = tasks.iter().map(|t| (t.to_string(), 10)).collect();
        spec.write(&dir).unwrap();
    }
    (root, model)
}

#[test]
fn each_task_is_answered_by_its_own_adapter_and_the_rest_by_the_base() {
    let (_root, model) = folder_with(&[
        (
            "drawer",
            &["open the top drawer", "open the bottom drawer"],
            5,
        ),
        (
            "reach",
            &["reach the red target", "reach the azure target"],
            5,
        ),
    ]);
    // A folder that is not a LoRA adapter (no adapter_config.json) is not one of the set.
    std::fs::create_dir_all(model.join("adapters/notes")).unwrap();
    let set = TaskAdapters::open(&model, &candle_core::Device::Cpu).unwrap();
    let names: Vec<&str> = set.adapters().iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["drawer", "reach"]);
    let chosen = |task: &str| set.choose(task).map(|a| a.name.clone());
    assert_eq!(chosen("open the top drawer").as_deref(), Some("drawer"));
    // Unseen phrases of a known template go to that template's adapter.
    assert_eq!(chosen("open the middle drawer").as_deref(), Some("drawer"));
    assert_eq!(chosen("reach the olive target").as_deref(), Some("reach"));
    // Nothing close: the bare base.
    assert_eq!(chosen("stack 2 red blocks on the green platform"), None);

    // Through the folder: `by-task` by name, and by the default-adapter file.
    let by_name = ModelFolder::open(&model, AdapterChoice::from_arg(Some(Path::new(BY_TASK))));
    let by_name = by_name.unwrap();
    assert!(by_name.by_task.is_some() && by_name.adapter.is_none());
    std::fs::write(model.join(DEFAULT_ADAPTER_FILE), format!("{BY_TASK}\n")).unwrap();
    let folder = ModelFolder::open(&model, AdapterChoice::Default).unwrap();
    assert!(folder.by_task.is_some());
    let bare = ModelFolder::open(&model, AdapterChoice::None).unwrap();
    let one = ModelFolder::open(&model, AdapterChoice::Given("drawer".into())).unwrap();
    assert!(bare.by_task.is_none());

    let image = image::RgbImage::from_pixel(128, 128, image::Rgb([90, 120, 150]));
    let ask = |folder: &ModelFolder, task: &str| {
        let instruction = folder.spec.instruction(
            "Franka",
            ControlPhrase::JointVelocity,
            task,
            vec![vec![0.1; 7]; folder.spec.history],
        );
        folder
            .model_for(task)
            .predict(&image, &instruction)
            .unwrap()
    };
    let drawer = "open the top drawer";
    // The set folds each adapter into the base's weights.
    let merged = ModelFolder {
        model: one.model.merge_adapter().unwrap(),
        ..one
    };
    assert_eq!(ask(&folder, drawer), ask(&merged, drawer));
    let stack = "stack 2 red blocks on the green platform";
    assert_eq!(ask(&folder, stack), ask(&bare, stack));
    assert_ne!(
        ask(&merged, drawer),
        ask(&bare, drawer),
        "the adapter changes the answer, so the routes above are told apart"
    );
}

#[test]
fn a_folder_without_adapters_or_with_another_prompt_is_refused_by_name() {
    let (_root, model) = folder_with(&[]);
    let err = TaskAdapters::open(&model, &candle_core::Device::Cpu).unwrap_err();
    assert!(err.to_string().contains("llarva fine-tune"), "{err}");
    let (_root, model) = folder_with(&[("odd", &["open the top drawer"], 3)]);
    let err = TaskAdapters::open(&model, &candle_core::Device::Cpu).unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("adapters/odd") && text.contains("h = 3"),
        "{text}"
    );
}

/// The eight-task model's own adapters: every task phrase the base was trained on goes to the
/// adapter of its task (the folder's name), and the two tasks without one to the base.
#[test]
fn the_eight_task_model_answers_each_phrase_with_its_tasks_adapter() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/llarva-kf8");
    let folder = ModelFolder::open(&model, AdapterChoice::Default).unwrap();
    let set = folder
        .by_task
        .as_ref()
        .expect("its default adapter is by-task");
    let kept: Vec<&str> = set.adapters().iter().map(|a| a.name.as_str()).collect();
    assert_eq!(kept.len(), 6, "{kept:?}");
    let task_of = |phrase: &str| match phrase.split(' ').next() {
        Some("reach") => Some("reach_target"),
        Some("pick") => Some("pick_and_lift"),
        Some("push") => Some("push_buttons"),
        Some("slide") => Some("slide_block"),
        Some("stack") => Some("stack_blocks"),
        Some("put") => Some("put_in_drawer"),
        _ => None, // destack ("take the ... off the stack") and open_drawer: the base
    };
    for phrase in folder.spec.tasks.keys() {
        let chosen = set.choose(phrase).map(|a| a.name.as_str());
        assert_eq!(chosen, task_of(phrase), "{phrase}");
    }
    // A combination of buttons no demo asked for still goes to the buttons' adapter.
    let unseen = "push the red button, then push the red button";
    assert_eq!(
        set.choose(unseen).map(|a| a.name.as_str()),
        Some("push_buttons")
    );
}
