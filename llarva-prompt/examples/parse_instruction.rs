//! Parse an instruction and an answer, check one against the other, and print both back.
//!
//! ```sh
//! cargo run -p llarva-prompt --example parse_instruction
//! cargo run -p llarva-prompt --example parse_instruction -- "You are a Franka robot using ..."
//! ```
//!
//! With an argument it parses that text instead of the built-in release phrasing, and prints
//! the error (with its byte offset) if the text is not an instruction.

use std::process::ExitCode;

use llarva_prompt::{Format, ImageSize, Instruction, Response};

/// An instruction as the public LLARVA release wrote its RLBench files ("the joint control",
/// "the previous five (including current) steps", "predict action of the next 1 step").
const RELEASE: &str = "<image>\nYou are a Franka robot using the joint control. The task is \
\"open the top drawer\", and the previous five (including current) steps are [[0, 0, 0, 0, 0, 0, \
0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0.0, -0.7854, 0.0, \
-2.3562, 0.0, 1.5708, 0.7854]]. Can you predict action of the next 1 step?";

fn main() -> ExitCode {
    let text = std::env::args()
        .nth(1)
        .unwrap_or_else(|| RELEASE.to_string());
    let instruction = match Instruction::parse(&text) {
        Ok(instruction) => instruction,
        Err(err) => {
            eprintln!("not an instruction: {err}");
            return ExitCode::from(2);
        }
    };
    println!("robot:    {}", instruction.robot);
    println!("control:  {}", instruction.control);
    println!("task:     {}", instruction.task);
    println!("history:  {} states", instruction.history.len());
    println!("horizon:  {:?}", instruction.horizon);
    println!("trace:    {}", instruction.ask_trace);
    let format = Format::default();
    println!("\ncanonical text:\n{}", instruction.to_text(&format));

    // An answer: the visual trace in pixels, then the next action (7 joint velocities and
    // the gripper, 1.0 = open).
    let answer_text = "The trajectory: [[64, 40], [60, 52], [57, 61]]. The next action step: \
                       [-0.0038, -0.0062, 0.0, -0.0336, -0.0223, -0.0722, 0.0599, 1.0]";
    let answer = match Response::parse(answer_text) {
        Ok(answer) => answer,
        Err(err) => {
            eprintln!("not an answer: {err}");
            return ExitCode::from(2);
        }
    };
    let image = ImageSize {
        width: 128,
        height: 128,
    };
    match answer.check(&instruction, Some(image)) {
        Ok(()) => println!(
            "\nthe answer fits the instruction: {}",
            answer.to_text(&format)
        ),
        Err(err) => println!("\nthe answer does not fit the instruction: {err}"),
    }
    ExitCode::SUCCESS
}
