//! The planner's integration tests (one binary): the golden corpus of the
//! rule planner, rule-based replanning, the VLM backends against a local
//! fake server speaking the OpenAI and Ollama wire formats, and the gRPC
//! contract module shared with `tests/contract`.

mod backends;
mod e2e;
mod golden;
mod replan;

#[path = "../../../../tests/contract/tests/contract/planner_logic.rs"]
mod contract_planner;
