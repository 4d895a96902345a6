//! One log for every x2c binary: `tracing` events on stderr, each with a level and a time
//! stamp, inside a span that names the process (`process{pipeline, stage, pid, generation}`),
//! filtered by `RUST_LOG` (default `info`). `--log-format json` (`x2c up`, `x2c demo`, any
//! command) or `X2C_LOG_FORMAT=json` makes every stderr line one JSON object
//! (`timestamp`, `level`, `fields.message`, `span.{pipeline, stage, pid, generation}`); the
//! supervisor passes the format to its stages through that variable.
//!
//! Stderr stays the channel of last resort: a stage that fails before or without the bus
//! still reports there, and the supervisor reads the message back with [`message_of`].

use std::sync::OnceLock;

/// How stderr lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines: time stamp, level, the process span, the message.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// The environment variable that carries the format to child processes.
pub const FORMAT_ENV: &str = "X2C_LOG_FORMAT";

impl LogFormat {
    /// The spelling of `--log-format` and of [`FORMAT_ENV`]: `text` or `json`.
    pub fn as_str(self) -> &'static str {
        match self {
            LogFormat::Text => "text",
            LogFormat::Json => "json",
        }
    }

    /// `X2C_LOG_FORMAT`, else text.
    pub fn from_env() -> LogFormat {
        match std::env::var(FORMAT_ENV).as_deref() {
            Ok("json") => LogFormat::Json,
            _ => LogFormat::Text,
        }
    }
}

static FORMAT: OnceLock<LogFormat> = OnceLock::new();

/// The format [`init`] chose (text before it ran).
pub fn format() -> LogFormat {
    FORMAT.get().copied().unwrap_or_default()
}

/// Installs the subscriber once per process; `format` None = from the environment. Also
/// exports the choice in `X2C_LOG_FORMAT`, so processes started from here log alike.
pub fn init(format: Option<LogFormat>) {
    init_with(format, tracing_subscriber::layer::Identity::new());
}

/// [`init`] with one more layer beside the log, which sees every event whatever `RUST_LOG`
/// says (its own filter decides): the bridge counts the connections Zenoh refuses this way,
/// since Zenoh reports them in its log alone.
pub fn init_with<L>(format: Option<LogFormat>, extra: L)
where
    L: tracing_subscriber::Layer<tracing_subscriber::Registry> + Send + Sync + 'static,
{
    use tracing_subscriber::prelude::*;
    let format = format.unwrap_or_else(LogFormat::from_env);
    if FORMAT.set(format).is_err() {
        return;
    }
    // Child processes inherit it. Set before any thread of ours exists (the first thing
    // every `main` does), which is what makes `set_var` sound.
    std::env::set_var(FORMAT_ENV, format.as_str());
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let registry = tracing_subscriber::registry().with(extra);
    // Plain text: the supervisor parses its children's lines (and zenoh's dependency tree
    // turns tracing-subscriber's colours on by default).
    let text = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .with_target(false);
    let _ = match format {
        LogFormat::Text => registry.with(text.with_filter(filter)).try_init(),
        LogFormat::Json => registry
            .with(
                text.json()
                    .with_current_span(true)
                    .with_span_list(false)
                    .with_filter(filter),
            )
            .try_init(),
    };
}

/// The span every line of a process runs in; enter it for the process's life. The pipeline
/// is filled in by [`record_pipeline`] once the config is read (a config error is still
/// reported inside the span, naming the stage).
pub fn process_span(stage: &str, generation: u32) -> tracing::Span {
    tracing::info_span!(
        "process",
        pipeline = tracing::field::Empty,
        stage = stage,
        pid = std::process::id(),
        generation = generation
    )
}

/// Names the pipeline in the current process span.
pub fn record_pipeline(name: &str) {
    tracing::Span::current().record("pipeline", name);
}

/// The level of one stderr line of an x2c process (`level` of a JSON line, the word after the
/// time stamp of a text line); `None` for a line of any other shape.
pub fn level_of(line: &str) -> Option<tracing::Level> {
    let word = if line.starts_with('{') {
        serde_json::from_str::<serde_json::Value>(line)
            .ok()?
            .get("level")?
            .as_str()?
            .to_string()
    } else {
        line.split_once(' ')?
            .1
            .trim_start()
            .split(' ')
            .next()?
            .to_string()
    };
    word.parse().ok()
}

/// Logs a line a child process wrote to stderr (the caller enters the child's span): its level
/// and message go through this process's log, so the supervisor's stderr is one format; a line
/// the child did not write through its log (a panic, a library's own output) is a warning.
///
/// In JSON, a child's own JSON line is written through whole instead: it already names its
/// process (its `span`: pipeline, stage, pid, generation) and carries its numbers as
/// `fields`, which re-logging its message alone would lose (the child's `RUST_LOG`, inherited,
/// has filtered it already).
pub fn relay(line: &str) {
    let line = line.trim_end();
    if FORMAT.get() == Some(&LogFormat::Json) && is_log_object(line) {
        use std::io::Write;
        let _ = writeln!(std::io::stderr().lock(), "{line}");
        return;
    }
    let msg = message_of(line);
    match level_of(line).unwrap_or(tracing::Level::WARN) {
        tracing::Level::ERROR => tracing::error!("{msg}"),
        tracing::Level::WARN => tracing::warn!("{msg}"),
        tracing::Level::INFO => tracing::info!("{msg}"),
        tracing::Level::DEBUG => tracing::debug!("{msg}"),
        _ => tracing::trace!("{msg}"),
    }
}

/// True for one JSON object with a level, a time stamp and a span: a line of an x2c process's
/// JSON log.
fn is_log_object(line: &str) -> bool {
    line.starts_with('{')
        && serde_json::from_str::<serde_json::Value>(line).is_ok_and(|v| {
            v["level"].is_string() && v["timestamp"].is_string() && v["span"].is_object()
        })
}

/// The message of one stderr line of an x2c process, without time stamp, level and span (for
/// the supervisor's one-line reports): `fields.message` of a JSON line; after the level and
/// the `process{...}:` span of a text line; a line of any other shape as it is.
pub fn message_of(line: &str) -> String {
    let line = line.trim_end();
    if line.starts_with('{') {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(line) {
            if let Some(m) = v["fields"]["message"].as_str() {
                return m.to_string();
            }
        }
        return line.to_string();
    }
    let mut rest = line;
    // `{timestamp} {LEVEL} ...`, the level right-aligned to five columns.
    if let Some((_ts, r)) = line.split_once(' ') {
        if let Some((level, r2)) = r.trim_start().split_once(' ') {
            if ["TRACE", "DEBUG", "INFO", "WARN", "ERROR"].contains(&level) {
                rest = r2.trim_start();
            }
        }
    }
    if rest.starts_with("process{") {
        let mut depth = 0usize;
        for (i, c) in rest.char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        let after = &rest[i + 1..];
                        return after.strip_prefix(": ").unwrap_or(after).to_string();
                    }
                }
                _ => {}
            }
        }
    }
    rest.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_come_back_from_either_format() {
        let text = "2026-12-17T23:30:01.123456Z ERROR process{pipeline=\"demo\" stage=\"regress\" pid=12 generation=0}: model /m.onnx: file not found";
        assert_eq!(message_of(text), "model /m.onnx: file not found");
        let padded = "2026-12-17T23:30:01.123456Z  INFO process{pipeline=\"demo\" stage=\"warp\" pid=12 generation=1}: ready";
        assert_eq!(message_of(padded), "ready");
        let json = r#"{"timestamp":"2026-12-17T23:30:01.1Z","level":"ERROR","fields":{"message":"model /m.onnx: file not found"},"span":{"stage":"regress"}}"#;
        assert_eq!(message_of(json), "model /m.onnx: file not found");
        assert_eq!(message_of("ffmpeg: some line"), "ffmpeg: some line");
        assert_eq!(level_of(text), Some(tracing::Level::ERROR));
        assert_eq!(level_of(padded), Some(tracing::Level::INFO));
        assert_eq!(level_of(json), Some(tracing::Level::ERROR));
        assert_eq!(level_of("ffmpeg: some line"), None);
    }
}
