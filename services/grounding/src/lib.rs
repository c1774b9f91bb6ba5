//! The grounding service.
