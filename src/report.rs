//! How every command prints what it did: text for people and, with `--json`, the same report
//! as one JSON object on the last line (what scripts read: `... --json | tail -n 1`).
//!
//! Everything goes through a locked stdout with `writeln!`, and a failed write is an error
//! like any other: a closed pipe (`x2c status --json | head -c 10`) reaches
//! [`x2c_shared::exit::main`] as `BrokenPipe` and the command exits 0 quietly.

use std::io::{self, Write};

use anyhow::Result;
use serde::Serialize;

/// A command's report: its JSON form is its `Serialize`, its text form this.
pub trait Report: Serialize {
    /// The text for people.
    fn human(&self, out: &mut dyn Write) -> io::Result<()>;
}

/// What `--json` means for a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Json {
    /// Text only.
    No,
    /// The text, then the JSON object as the last line.
    Also,
    /// The JSON object only (`x2c status --json`: a snapshot a script parses whole).
    Instead,
}

impl Json {
    /// `--json` of a command whose JSON follows its text.
    pub fn also(flag: bool) -> Json {
        if flag {
            Json::Also
        } else {
            Json::No
        }
    }

    /// `--json` of a command whose JSON replaces its text.
    pub fn instead(flag: bool) -> Json {
        if flag {
            Json::Instead
        } else {
            Json::No
        }
    }
}

/// Prints `r` as `json` says.
pub fn print(r: &impl Report, json: Json) -> Result<()> {
    let mut out = io::stdout().lock();
    if json != Json::Instead {
        r.human(&mut out)?;
    }
    if json != Json::No {
        writeln!(out, "{}", serde_json::to_string(r)?)?;
    }
    Ok(())
}

/// One line of text on stdout (a command whose whole report is that line).
pub fn line(text: impl std::fmt::Display) -> Result<()> {
    writeln!(io::stdout().lock(), "{text}")?;
    Ok(())
}
