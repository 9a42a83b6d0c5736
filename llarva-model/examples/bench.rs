//! The measurements of `llarva bench` without the command line: `cargo run --release -p
//! llarva-model --example bench [-- --quick] [-- --json]`.
#![allow(missing_docs)]

fn main() -> llarva_model::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let config = llarva_model::bench::BenchConfig {
        quick: args.iter().any(|a| a == "--quick"),
        ..Default::default()
    };
    let report = llarva_model::bench::run(&config, &mut |what| eprintln!("{what}"))?;
    print!("{}", report.table());
    if args.iter().any(|a| a == "--json") {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
    }
    Ok(())
}
