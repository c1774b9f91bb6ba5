//! The walking policy: TorchScript weights, the native and tract-onnx paths,
//! and the independent numpy reference (`tests/fixtures/policy_reference.json`,
//! written by `tests/peers/policy_onnxruntime.py --write-fixture`).

use cybo_execution::gait::{BaseVelocity, GaitId};
use cybo_execution::onnx::{TractPolicy, export_policy_onnx};
use cybo_execution::policy::{
    ACTIONS, Conditioning, DEFAULT_ANGLES, LegPolicy, LegProprio, LstmState, NativePolicy, OBS_DIM, PolicyWeights,
    WalkingController,
};
use cybo_locomotion::error::{LocoError, Result};
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub(crate) fn motion_pt() -> Vec<u8> {
    std::fs::read(root().join("../../crates/cybo-g1/third_party/unitree/unitree_rl_gym/deploy/pre_train/g1/motion.pt"))
        .unwrap()
}

fn committed_onnx() -> Vec<u8> {
    std::fs::read(root().join("data/g1_motion_policy.onnx")).unwrap()
}

struct Fixture {
    obs: Vec<[f32; OBS_DIM]>,
    actions: Vec<Vec<f64>>,
    h_final: Vec<f64>,
}

fn fixture() -> Fixture {
    let text = std::fs::read_to_string(root().join("tests/fixtures/policy_reference.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let rows = |k: &str| -> Vec<Vec<f64>> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect())
            .collect()
    };
    let obs = rows("obs")
        .into_iter()
        .map(|r| {
            let mut o = [0.0f32; OBS_DIM];
            for (d, s) in o.iter_mut().zip(&r) {
                *d = *s as f32;
            }
            o
        })
        .collect();
    let h_final = v["h_final"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    Fixture { obs, actions: rows("actions"), h_final }
}

fn initial_state(w: &PolicyWeights) -> LstmState {
    let mut s = LstmState::zeros();
    s.h.copy_from_slice(&w.h0);
    s.c.copy_from_slice(&w.c0);
    s
}

#[test]
fn weights_load_with_the_documented_shapes() {
    let w = PolicyWeights::from_torchscript_zip(&motion_pt()).unwrap();
    assert_eq!(w.w_ih.len(), 256 * 47);
    assert_eq!(w.w_hh.len(), 256 * 64);
    assert_eq!(w.w1.len(), 32 * 64);
    assert_eq!(w.w2.len(), 12 * 32);
    assert_eq!(w.fused_gate_matrix().len(), 256 * 111);
}

#[test]
fn committed_onnx_file_is_the_export_of_motion_pt() {
    let w = PolicyWeights::from_torchscript_zip(&motion_pt()).unwrap();
    let bytes = export_policy_onnx(&w);
    let path = root().join("data/g1_motion_policy.onnx");
    if std::env::var_os("CYBO_REGEN").is_some() {
        std::fs::write(&path, &bytes).unwrap();
    }
    assert!(committed_onnx() == bytes, "data/g1_motion_policy.onnx is stale: rerun with CYBO_REGEN=1");
}

#[test]
fn native_tract_and_reference_agree() {
    let w = PolicyWeights::from_torchscript_zip(&motion_pt()).unwrap();
    let fx = fixture();
    let mut native = NativePolicy::new(&w);
    let mut tract = TractPolicy::from_onnx_bytes(&committed_onnx()).unwrap();
    tract.set_state(initial_state(&w));
    let (mut nat_vs_tract, mut nat_vs_ref, mut tract_vs_ref) = (0.0f64, 0.0f64, 0.0f64);
    for (o, a_ref) in fx.obs.iter().zip(&fx.actions) {
        let a = native.forward(o);
        let b = tract.forward(o, None).unwrap();
        for j in 0..ACTIONS {
            nat_vs_tract = nat_vs_tract.max(f64::from((a[j] - b[j]).abs()));
            nat_vs_ref = nat_vs_ref.max((f64::from(a[j]) - a_ref[j]).abs());
            tract_vs_ref = tract_vs_ref.max((f64::from(b[j]) - a_ref[j]).abs());
        }
    }
    eprintln!("max |diff|: native-tract {nat_vs_tract:.2e}, native-ref {nat_vs_ref:.2e}, tract-ref {tract_vs_ref:.2e}");
    assert!(nat_vs_tract <= 1e-5, "native vs tract {nat_vs_tract}");
    assert!(nat_vs_ref <= 1e-5, "native vs reference {nat_vs_ref}");
    assert!(tract_vs_ref <= 1e-5, "tract vs reference {tract_vs_ref}");
    for (h, r) in native.state().h.iter().zip(&fx.h_final) {
        assert!((f64::from(*h) - r).abs() <= 1e-5);
    }
    assert_eq!(tract.conditioning(), Conditioning::CommandProfile);
}

#[derive(Debug, Default)]
struct GaitAware {
    seen: Vec<Option<GaitId>>,
    cmds: Vec<[f32; 3]>,
}

impl LegPolicy for GaitAware {
    fn conditioning(&self) -> Conditioning {
        Conditioning::GaitInput
    }
    fn step(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        self.seen.push(gait);
        self.cmds.push([obs[6], obs[7], obs[8]]);
        Ok([0.0; ACTIONS])
    }
    fn reset(&mut self) {}
}

#[test]
fn gait_input_policies_get_the_id_others_the_profile() {
    let proprio = LegProprio { gyro: [0.0; 3], quat_wxyz: [1.0, 0.0, 0.0, 0.0], q: DEFAULT_ANGLES, dq: [0.0; ACTIONS] };
    let fast = BaseVelocity { vx: 1.0, vy: 0.0, wz: 0.0 };
    let carry = GaitId::parse("gait", 4).unwrap();
    let mut aware = WalkingController::new(GaitAware::default());
    aware.step(&proprio, carry, fast, 0.0).unwrap();
    assert_eq!(aware.policy().seen, vec![Some(carry)]);
    assert_eq!(aware.policy().cmds[0][0], 2.0, "unclipped command × 2");

    let mut native = WalkingController::new(NativePolicy::from_torchscript_zip(&motion_pt()).unwrap());
    let t = native.step(&proprio, carry, fast, 0.0).unwrap();
    // targets are action × 0.25 + default
    for j in 0..ACTIONS {
        let want = f64::from(t.action[j]) * 0.25 + DEFAULT_ANGLES[j];
        assert!((t.q[j] - want).abs() < 1e-12);
    }
    assert_eq!(t.kp[3], 150.0);
    assert_eq!(t.kd[3], 4.0);
    let mut bad = proprio.clone();
    bad.dq[5] = f64::NAN;
    let err = native.step(&bad, carry, fast, 0.02).unwrap_err();
    assert!(matches!(err, LocoError::InvalidArgument { ref field, .. } if field == "proprio.dq[5]"));
}
