//! Property tests: printer and parser are inverses, and the prefix automaton accepts exactly the
//! canonical answers of a shape.

use llarva_prompt::{
    AnswerOrder, AnswerShape, ControlPhrase, Format, Grounding, ImageSize, Instruction, Point,
    Response, ResponsePrefix,
};
use proptest::prelude::*;

/// A number on the grid of `decimals` places.
fn grid_number(decimals: u8) -> impl Strategy<Value = f64> {
    let scale = 10f64.powi(i32::from(decimals));
    (-40_000i64..40_000).prop_map(move |k| k as f64 / scale)
}

/// A number on the grid of `decimals` places with at most three integer digits.
fn small_grid_number(decimals: u8) -> impl Strategy<Value = f64> {
    let scale = 10i64.pow(u32::from(decimals));
    let bound = (1000 * scale - 1).min(40_000);
    (-bound..=bound).prop_map(move |k| k as f64 / scale as f64)
}

fn rows(decimals: u8, max_rows: usize, max_dim: usize) -> impl Strategy<Value = Vec<Vec<f64>>> {
    (1..=max_dim).prop_flat_map(move |dim| {
        prop::collection::vec(
            prop::collection::vec(grid_number(decimals), dim),
            0..=max_rows,
        )
    })
}

fn control() -> impl Strategy<Value = ControlPhrase> {
    prop_oneof![
        Just(ControlPhrase::JointVelocity),
        Just(ControlPhrase::DeltaJointPosition),
        Just(ControlPhrase::AbsoluteJointPosition),
        Just(ControlPhrase::DeltaEndEffector),
        Just(ControlPhrase::AbsoluteEndEffector),
        Just(ControlPhrase::EndEffectorKeyframe),
        "[a-z]{2,9}( [a-z]{2,9})?"
            .prop_map(|t| ControlPhrase::from_text(&t))
            .prop_filter("other modes only", |m| matches!(m, ControlPhrase::Other(_))),
    ]
}

fn format() -> impl Strategy<Value = Format> {
    (0u8..=6, prop::bool::ANY).prop_map(|(decimals, actions_first)| Format {
        decimals,
        order: if actions_first {
            AnswerOrder::ActionsFirst
        } else {
            AnswerOrder::TraceFirst
        },
    })
}

fn instruction(decimals: u8) -> impl Strategy<Value = Instruction> {
    (
        "[A-Z][A-Za-z0-9]{0,8}",
        control(),
        "[a-z0-9][a-z0-9 ,.'-]{0,40}",
        rows(decimals, 16, 8),
        prop::option::of(1usize..=32),
        prop::bool::ANY,
    )
        .prop_map(
            |(robot, control, task, history, horizon, ask_trace)| Instruction {
                robot,
                control,
                task,
                history,
                horizon,
                ask_trace,
            },
        )
}

fn points(image: ImageSize, max: usize) -> impl Strategy<Value = Vec<Point>> {
    prop::collection::vec(
        (0..image.width as i32, 0..image.height as i32).prop_map(|(x, y)| Point { x, y }),
        1..=max,
    )
}

/// A shape and a response of that shape whose numbers lie on the shape's grid.
fn shaped_response() -> impl Strategy<Value = (AnswerShape, Response)> {
    (
        1usize..=4,
        1usize..=8,
        prop::option::of(1usize..=12),
        (1u32..=300, 1u32..=300),
        format(),
    )
        .prop_flat_map(|(steps, dim, trace, (width, height), format)| {
            let image = ImageSize { width, height };
            let mut shape = AnswerShape::new(steps, dim).with_format(format);
            if let Some(max) = trace {
                shape = shape.with_trace(max, image);
            }
            let decimals = format.decimals;
            let actions = prop::collection::vec(
                // Within the automaton's default three integer digits.
                prop::collection::vec(small_grid_number(decimals), dim),
                steps,
            );
            let trace = match trace {
                Some(max) => points(image, max).prop_map(Some).boxed(),
                None => Just(None).boxed(),
            };
            (Just(shape), actions, trace)
                .prop_map(|(shape, actions, trace)| (shape, Response { trace, actions }))
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn instruction_parse_of_print_is_identity(
        (format, instruction) in format().prop_flat_map(|f| (Just(f), instruction(f.decimals)))
    ) {
        let text = instruction.to_text(&format);
        let parsed = Instruction::parse(&text).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        prop_assert_eq!(&parsed, &instruction);
        // With the image tag of a dataset record, too.
        let tagged = Instruction::parse(&format!("<image>\n{text}")).unwrap();
        prop_assert_eq!(tagged, instruction);
    }

    #[test]
    fn instruction_print_of_parse_is_identity(
        (format, instruction) in format().prop_flat_map(|f| (Just(f), instruction(f.decimals)))
    ) {
        let canonical = instruction.to_text(&format);
        let reprinted = Instruction::parse(&canonical).unwrap().to_text(&format);
        prop_assert_eq!(reprinted, canonical);
    }

    #[test]
    fn response_round_trips((shape, response) in shaped_response()) {
        let text = response.to_text(&shape.format);
        let parsed = Response::parse(&text).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
        prop_assert_eq!(&parsed, &response);
        prop_assert_eq!(parsed.to_text(&shape.format), text);
    }

    #[test]
    fn every_prefix_of_a_valid_answer_is_accepted((shape, response) in shaped_response()) {
        let text = response.to_text(&shape.format);
        let mut prefix = ResponsePrefix::new(shape).unwrap();
        for (i, c) in text.chars().enumerate() {
            prop_assert!(!prefix.is_complete(), "complete too early at {} in {}", i, text);
            prop_assert!(prefix.allowed().contains(c), "{:?} not allowed at {} in {}", c, i, text);
            prop_assert!(prefix.push(c), "rejected at {} in {}", i, text);
        }
        prop_assert!(prefix.is_complete(), "not complete: {}", text);
        prop_assert!(prefix.allowed().is_empty());
    }

    #[test]
    fn trace_spans_hold_the_points_and_start_where_the_automaton_points(
        (shape, response) in shaped_response()
    ) {
        let text = response.to_text(&shape.format);
        let spans = response.trace_spans(&shape.format);
        let points = response.trace.clone().unwrap_or_default();
        prop_assert_eq!(spans.len(), points.len());
        for (span, p) in spans.iter().zip(&points) {
            prop_assert_eq!(&text[span[0].clone()], p.x.to_string());
            prop_assert_eq!(&text[span[1].clone()], p.y.to_string());
        }
        // The automaton is at a point's start exactly where a span of x begins.
        let starts: Vec<usize> = spans.iter().map(|s| s[0].start).collect();
        let mut prefix = ResponsePrefix::new(shape).unwrap();
        for (i, c) in text.char_indices() {
            prop_assert_eq!(prefix.at_point_start(), starts.contains(&i), "at {} in {}", i, text);
            prop_assert!(prefix.push(c));
        }
    }

    #[test]
    fn action_spans_are_where_the_automaton_is_inside_each_action(
        (shape, response) in shaped_response()
    ) {
        let text = response.to_text(&shape.format);
        let spans = response.action_spans(&shape.format);
        prop_assert_eq!(spans.len(), response.actions.len());
        let mut prefix = ResponsePrefix::new(shape).unwrap();
        for (i, c) in text.char_indices() {
            let inside = spans.iter().position(|s| s.contains(&i));
            // Before an action's closing `]` the automaton is still inside it.
            let action = prefix.in_action().filter(|_| c != ']');
            prop_assert_eq!(action, inside, "at {} in {}", i, text);
            prop_assert!(prefix.push(c));
        }
    }

    #[test]
    fn forced_text_is_what_every_valid_answer_writes_next((shape, response) in shaped_response()) {
        let text = response.to_text(&shape.format);
        let mut prefix = ResponsePrefix::new(shape).unwrap();
        for (i, c) in text.char_indices() {
            let forced = prefix.forced();
            prop_assert!(text[i..].starts_with(&forced), "{:?} forced at {} in {}", forced, i, text);
            // Forced means one choice: where more than one character may follow, none is forced.
            prop_assert_eq!(forced.is_empty(), prefix.allowed().len() != 1);
            prop_assert!(prefix.push(c));
        }
        prop_assert_eq!(prefix.forced(), "");
    }

    #[test]
    fn corruptions_are_rejected_or_still_valid(
        (shape, response) in shaped_response(),
        position in any::<prop::sample::Index>(),
        kind in 0u8..3,
        replacement in prop::sample::select(&[
            '0', '1', '9', '-', '.', ',', ' ', '[', ']', 'T', 'e', ':', '@', '#', '!', ';',
        ][..]),
    ) {
        let text = response.to_text(&shape.format);
        let mut chars: Vec<char> = text.chars().collect();
        let at = position.index(chars.len());
        match kind {
            0 => { chars.remove(at); }
            1 => chars.insert(at, replacement),
            _ => chars[at] = replacement,
        }
        let corrupted: String = chars.into_iter().collect();
        if corrupted == text {
            return Ok(());
        }
        if ResponsePrefix::is_answer(shape, &corrupted) {
            // The automaton may only accept what is itself a valid canonical answer.
            let parsed = Response::parse(&corrupted).unwrap();
            prop_assert_eq!(parsed.to_text(&shape.format), corrupted.clone());
            prop_assert_eq!(parsed.actions.len(), shape.steps);
            prop_assert!(parsed.actions.iter().all(|a| a.len() == shape.action_dim));
            if let Some(points) = &parsed.trace {
                prop_assert!(points.iter().all(|p| shape.image.contains(*p)));
                prop_assert!(points.len() <= shape.max_trace_points);
            }
        }
        if "@#!;".contains(replacement) && kind > 0 {
            prop_assert!(!ResponsePrefix::accepts(shape, &corrupted));
        }
    }

    #[test]
    fn parsers_never_panic(text in "\\PC{0,200}") {
        let _ = Instruction::parse(&text);
        let _ = Response::parse(&text);
        let _ = Grounding::parse(&text);
        let _ = Grounding::parse_answer(&text);
    }

    #[test]
    fn grounding_questions_and_answers_round_trip(
        object in "\\PC{1,40}",
        x in -5i32..2000,
        y in -5i32..2000,
    ) {
        let question = Grounding::new(object);
        let text = question.to_text();
        prop_assert_eq!(&Grounding::parse(&text).unwrap(), &question);
        prop_assert_eq!(Grounding::parse(&format!("<image>\n{text}")).unwrap(), question);
        let at = Point { x, y };
        let answer = Grounding::answer_text(at);
        prop_assert_eq!(Grounding::parse_answer(&answer).unwrap(), at);
        // Without its last character neither parses.
        prop_assert!(Grounding::parse(&text[..text.len() - 1]).is_err());
        prop_assert!(Grounding::parse_answer(&answer[..answer.len() - 1]).is_err());
    }

    #[test]
    fn truncated_canonical_text_never_panics(
        instruction in instruction(4),
        cut in any::<prop::sample::Index>(),
    ) {
        let text = instruction.to_string();
        let mut at = cut.index(text.len() + 1);
        while !text.is_char_boundary(at) {
            at -= 1;
        }
        let head = &text[..at];
        if at < text.len() {
            // Canonical text ends with `?`, so every strict prefix is incomplete.
            let err = Instruction::parse(head).unwrap_err();
            prop_assert!(err.offset().is_some_and(|o| o <= head.len()), "{}", err);
        }
    }
}
