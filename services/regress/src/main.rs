use clap::Parser;
use x2c_shared::msg::Stage;
use x2c_shared::runtime::{StageCli, StageRuntime};

fn main() {
    x2c_shared::exit::quiet_broken_pipe();
    x2c_shared::log::init(None);
    let cli = StageCli::parse();
    let span = x2c_shared::log::process_span(Stage::Regress.as_str(), cli.args.generation);
    let _in_span = span.enter();
    let result = StageRuntime::start(Stage::Regress, &cli.args)
        .map_err(anyhow::Error::from)
        .and_then(|mut rt| x2c_regress::run(&mut rt));
    if let Err(e) = result {
        let code = x2c_shared::exit::code_of(e.chain(), x2c_model::is_permanent);
        if code != x2c_shared::exit::OK {
            tracing::error!("{e:#}");
        }
        std::process::exit(code);
    }
}
