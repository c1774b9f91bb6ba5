//! Contract tests: each module starts one service's real gRPC server on
//! `127.0.0.1:0` (bound before the server starts, so no readiness sleeps)
//! and checks health, reflection and every RPC's current contract.

mod support;

mod agent;
mod agent_fakes;
mod agent_http;
mod agent_store;
mod bridge;
mod bridge_g1;
mod execution;
mod grounding;
mod grounding_logic;
mod moved;
mod planner;
mod planner_logic;
mod runtime;
mod supervisor;
mod supervisor_eval;
mod telemetry;
mod up;
