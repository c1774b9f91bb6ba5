//! `cybo validate FILE`: parse and validate a plan, report every error with its path.

use cybo_model::ValidationErrors;
use std::path::Path;

/// Exit code of an invalid plan.
pub const EXIT_INVALID: u8 = 2;
/// Exit code of an I/O error (file missing or unreadable).
pub const EXIT_IO: u8 = 1;

/// The outcome of validating one file.
#[derive(Debug)]
pub enum Outcome {
    /// The plan parses and validates.
    Valid(cybo_model::Plan),
    /// The plan does not parse or does not validate.
    Invalid(ValidationErrors),
    /// The file could not be read.
    Io(std::io::Error),
}

impl Outcome {
    /// The process exit code for this outcome.
    pub fn exit_code(&self) -> u8 {
        match self {
            Outcome::Valid(_) => 0,
            Outcome::Invalid(_) => EXIT_INVALID,
            Outcome::Io(_) => EXIT_IO,
        }
    }

    /// What `cybo validate` prints for this outcome (`name` is the file as given).
    pub fn report(&self, name: &str) -> String {
        match self {
            Outcome::Valid(plan) => {
                format!("OK: {name}: plan {:?} with {} subtask(s)\n", plan.task_id, plan.subtasks.len())
            }
            Outcome::Invalid(errors) => {
                let mut out = format!("invalid plan: {name}: {} error(s)\n", errors.errors.len());
                for e in &errors.errors {
                    let path = if e.path.is_empty() { "(document)" } else { e.path.as_str() };
                    out.push_str(&format!("  {path}: {}\n", e.message));
                }
                out
            }
            Outcome::Io(e) => format!("error: cannot read {name}: {e}\n"),
        }
    }
}

/// Validates plan JSON text.
pub fn validate_text(text: &str) -> Outcome {
    match cybo_model::parse_plan_json(text) {
        Ok(plan) => Outcome::Valid(plan),
        Err(errors) => Outcome::Invalid(errors),
    }
}

/// Validates the plan file at `path` (`-` reads standard input).
pub fn validate_file(path: &Path) -> Outcome {
    let text =
        if path == Path::new("-") { std::io::read_to_string(std::io::stdin()) } else { std::fs::read_to_string(path) };
    match text {
        Ok(text) => validate_text(&text),
        Err(e) => Outcome::Io(e),
    }
}
