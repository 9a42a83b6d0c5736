//! One module per command of the `llarva` binary, and the pieces they share (scene flags and
//! progress bars, JSON output, the default model folder).

pub mod bench;
pub mod data;
pub mod demos;
pub mod eval;
pub mod image_bc;
pub mod keyframe;
pub mod model_dir;
pub mod output;
pub mod predict;
pub mod sim_args;
pub mod train;
