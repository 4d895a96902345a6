use clap::Parser;
use x2c_shared::msg::Stage;
use x2c_shared::runtime::{StageCli, StageRuntime};

fn main() {
    x2c_shared::log::init(None);
    let cli = StageCli::parse();
    let span = x2c_shared::log::process_span(Stage::Warp.as_str(), cli.args.generation);
    x2c_shared::exit::main(span, x2c_face::is_permanent, || {
        let mut rt = StageRuntime::start(Stage::Warp, &cli.args)?;
        x2c_warp::run(&mut rt)
    });
}
