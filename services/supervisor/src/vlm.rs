//! Optional VLM-assisted semantic verification through the planner's
//! `Verify` (§III-C), off by default.
//!
//! Consulted only when geometry is not enough: the verdict is uncertain, or
//! the subtask has no geometric success condition. Geometry takes
//! precedence: the VLM never turns a verdict into `done`; when it disagrees
//! with the geometric reading (Done by the success conditions) the verdict
//! asks for re-observation, and a `done` is held back as `in_progress`.

use std::time::Duration;

use cybo_model::{ConditionKind, Diagnostic, Subtask, SubtaskStatus, Verdict};
use cybo_proto::v1 as pb;
use cybo_proto::v1::planner_service_client::PlannerServiceClient;
use cybo_runtime::TracedChannel;
use serde::{Deserialize, Serialize};
use tonic::transport::Endpoint;

/// Settings of the VLM verification.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlmConfig {
    /// Off by default.
    pub enabled: bool,
    /// The planner service's address, e.g. `http://127.0.0.1:50052`.
    pub planner: String,
    /// Budget of one Verify call, ms; past it the verdict stays geometric.
    pub timeout_ms: u64,
}

impl Default for VlmConfig {
    fn default() -> Self {
        VlmConfig { enabled: false, planner: "http://127.0.0.1:50052".to_owned(), timeout_ms: 2_000 }
    }
}

/// Whether the VLM should be asked about this verdict.
pub fn wanted(verdict: &Verdict) -> bool {
    let geometric_success = verdict.predicates.iter().any(|r| r.kind == ConditionKind::Success);
    verdict.uncertain || !geometric_success
}

/// What the geometry says about completion: every success condition satisfied.
pub fn geometric_done(verdict: &Verdict) -> bool {
    verdict.predicates.iter().filter(|r| r.kind == ConditionKind::Success).all(|r| r.satisfied)
}

/// Folds the VLM's judgment into the verdict (geometry takes precedence).
pub fn apply(verdict: &mut Verdict, completed: bool, rationale: &str) {
    verdict.diagnostics.push(Diagnostic {
        name: "vlm.completed".to_owned(),
        value: if completed { 1.0 } else { 0.0 },
        unit: "bool".into(),
    });
    if completed == geometric_done(verdict) {
        return;
    }
    verdict.reobserve = true;
    if verdict.status == SubtaskStatus::Done {
        verdict.status = SubtaskStatus::InProgress;
    }
    let says = if completed { "completed" } else { "not completed" };
    let note = format!("VLM verification disagrees ({says}: {rationale}): re-observe");
    if verdict.reason.is_empty() {
        verdict.reason = note;
    } else {
        verdict.reason = format!("{}; {note}", verdict.reason);
    }
}

/// A lazily connected client of the planner's Verify.
#[derive(Debug, Clone)]
pub struct Verifier {
    client: PlannerServiceClient<TracedChannel>,
    timeout: Duration,
}

/// Why a Verify call gave no judgment.
#[derive(Debug, thiserror::Error)]
pub enum VerifyError {
    #[error("invalid planner address `{0}`")]
    Address(String),
    #[error("planner Verify failed: {0}")]
    Rpc(#[from] tonic::Status),
    #[error("planner Verify timed out")]
    Timeout,
}

impl Verifier {
    /// A client for `config.planner`; connects on first use. Needs a Tokio
    /// runtime.
    pub fn new(config: &VlmConfig) -> Result<Self, VerifyError> {
        let endpoint =
            Endpoint::from_shared(config.planner.clone()).map_err(|_| VerifyError::Address(config.planner.clone()))?;
        let timeout = Duration::from_millis(config.timeout_ms.max(1));
        Ok(Verifier { client: PlannerServiceClient::new(TracedChannel::new(endpoint.connect_lazy())), timeout })
    }

    /// Asks the planner whether the subtask is completed.
    pub async fn verify(&self, subtask: &Subtask, verdict: &Verdict) -> Result<(bool, String), VerifyError> {
        let request = pb::VerifyRequest {
            subtask: Some(subtask.into()),
            // The supervisor receives no image; the planner judges from the
            // subtask and the diagnostics.
            image: None,
            diagnostics: verdict.diagnostics.iter().map(Into::into).collect(),
        };
        let mut client = self.client.clone();
        match tokio::time::timeout(self.timeout, client.verify(request)).await {
            Err(_) => Err(VerifyError::Timeout),
            Ok(Err(status)) => Err(status.into()),
            Ok(Ok(resp)) => {
                let r = resp.into_inner();
                Ok((r.completed, r.rationale))
            }
        }
    }
}
