//! The bridge service.
