//! The supervisor service.
