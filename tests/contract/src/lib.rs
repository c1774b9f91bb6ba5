//! Contract tests live in `tests/contract.rs` (one binary, one module per service).
