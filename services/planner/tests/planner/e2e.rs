//! The optional end-to-end check against a real llama.cpp server
//! (`services/planner/scripts/e2e-llama.sh` starts one and runs this).

use cybo_planner::settings::{BackendKind, PlannerSettings};
use cybo_planner::{Planner, PlannerError, Scene, VlmError};

#[tokio::test]
#[ignore = "needs a llama.cpp server: run services/planner/scripts/e2e-llama.sh"]
async fn llama_cpp_end_to_end() -> anyhow::Result<()> {
    let base = std::env::var("PLANNER_E2E_BASE_URL")?;
    let model = std::env::var("PLANNER_E2E_MODEL").unwrap_or_else(|_| "gemma-3-270m".to_owned());
    let settings = PlannerSettings {
        backend: BackendKind::Openai,
        base_url: base,
        model,
        send_image: false,
        request_timeout_ms: 600_000,
        max_tokens: 3_000,
        max_attempts: 3,
        ..PlannerSettings::default()
    };
    let planner = Planner::with_settings(&cybo_runtime::Config::default(), &settings, &Default::default())?;
    let scene = Scene::from(&crate::golden::scene("tidy_desk")?);
    match planner.plan_instruction("Help me tidy up the desk.", &scene, "", None).await {
        Ok(p) => {
            cybo_model::validate_plan(&p.plan).map_err(|e| anyhow::anyhow!("{e}"))?;
            println!("valid plan after {} model calls:\n{}", p.attempts, p.plan.to_json_pretty());
        }
        Err(e @ PlannerError::Vlm(VlmError::Invalid { .. } | VlmError::Truncated { .. } | VlmError::Refused(_))) => {
            println!("the path works; the model gave no valid plan: {e}");
        }
        Err(e) => anyhow::bail!("end-to-end failure: {e}"),
    }
    Ok(())
}
