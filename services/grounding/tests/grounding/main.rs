//! Integration tests of the grounding service: synthetic frames of known
//! geometry (a ray caster of our own), the full pipeline, and a real server.

#[path = "../support/raycast.rs"]
mod raycast;

mod lift;
mod pipeline;
mod segmenter;
mod service;
