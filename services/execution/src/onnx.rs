//! The same walking policy as an ONNX graph, written by us from the raw
//! weights, and run with tract-onnx.
//!
//! The graph is the LSTM cell unrolled into plain gate ops (opset 13), so any
//! runtime runs it without an LSTM kernel and with the state explicit:
//!
//! ```text
//! inputs  obs [1,47], h_in [1,64], c_in [1,64]
//! x      = Concat(obs, h_in)                       [1,111]
//! gates  = Gemm(x, W_gate, b_ih + b_hh, transB=1)  [1,256]   W_gate = [W_ih | W_hh]
//! i,f,g,o = Split(gates)                            4 × [1,64]
//! c_out  = Sigmoid(f)·c_in + Sigmoid(i)·Tanh(g)
//! h_out  = Sigmoid(o)·Tanh(c_out)
//! action = Gemm(Elu(Gemm(h_out, W1, b1)), W2, b2)  [1,12]
//! outputs action, h_out, c_out
//! ```
//!
//! The committed file `services/execution/data/g1_motion_policy.onnx` is what
//! [`export_policy_onnx`] writes for `motion.pt`; a test keeps the two equal.

use crate::error::{ExecError, Result};
use crate::gait::GaitId;
use crate::policy::{
    ACTIONS, Conditioning, FUSED_IN, GATES, HIDDEN, LegPolicy, LstmState, MLP_HIDDEN, OBS_DIM, PolicyWeights,
};
use prost::Message;
use tract_onnx::pb;
use tract_onnx::prelude::*;

/// Name of the optional gait input a gait-conditioned policy declares
/// (a `[1, 1]` float holding the gait id).
pub const GAIT_INPUT: &str = "gait_id";

const FLOAT: i32 = 1; // TensorProto.DataType.FLOAT
const ATTR_FLOAT: i32 = 1; // AttributeProto.AttributeType.FLOAT
const ATTR_INT: i32 = 2; // AttributeProto.AttributeType.INT

fn initializer(name: &str, dims: &[i64], data: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_owned(),
        dims: dims.to_vec(),
        data_type: FLOAT,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    pb::ValueInfoProto {
        name: name.to_owned(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|d| Dimension { value: Some(Value::DimValue(*d)), ..Default::default() })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn node(op: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<pb::AttributeProto>) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.to_owned(),
        name: format!("{op}_{}", outputs.first().copied().unwrap_or("out")),
        input: inputs.iter().map(|s| (*s).to_owned()).collect(),
        output: outputs.iter().map(|s| (*s).to_owned()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto { name: name.to_owned(), r#type: ATTR_INT, i: v, ..Default::default() }
}

fn attr_float(name: &str, v: f32) -> pb::AttributeProto {
    pb::AttributeProto { name: name.to_owned(), r#type: ATTR_FLOAT, f: v, ..Default::default() }
}

/// Writes the ONNX model (bytes of a `ModelProto`) of the policy.
pub fn export_policy_onnx(w: &PolicyWeights) -> Vec<u8> {
    let nodes = vec![
        node("Concat", &["obs", "h_in"], &["x"], vec![attr_int("axis", 1)]),
        node("Gemm", &["x", "W_gate", "b_gate"], &["gates"], vec![attr_int("transB", 1)]),
        node("Split", &["gates"], &["gate_i", "gate_f", "gate_g", "gate_o"], vec![attr_int("axis", 1)]),
        node("Sigmoid", &["gate_i"], &["i"], vec![]),
        node("Sigmoid", &["gate_f"], &["f"], vec![]),
        node("Tanh", &["gate_g"], &["g"], vec![]),
        node("Sigmoid", &["gate_o"], &["o"], vec![]),
        node("Mul", &["f", "c_in"], &["fc"], vec![]),
        node("Mul", &["i", "g"], &["ig"], vec![]),
        node("Add", &["fc", "ig"], &["c_out"], vec![]),
        node("Tanh", &["c_out"], &["tanh_c"], vec![]),
        node("Mul", &["o", "tanh_c"], &["h_out"], vec![]),
        node("Gemm", &["h_out", "W1", "b1"], &["z1"], vec![attr_int("transB", 1)]),
        node("Elu", &["z1"], &["a1"], vec![attr_float("alpha", 1.0)]),
        node("Gemm", &["a1", "W2", "b2"], &["action"], vec![attr_int("transB", 1)]),
    ];
    let graph = pb::GraphProto {
        name: "g1_motion_policy".into(),
        node: nodes,
        initializer: vec![
            initializer("W_gate", &[GATES as i64, FUSED_IN as i64], &w.fused_gate_matrix()),
            initializer("b_gate", &[GATES as i64], &w.fused_gate_bias()),
            initializer("W1", &[MLP_HIDDEN as i64, HIDDEN as i64], &w.w1),
            initializer("b1", &[MLP_HIDDEN as i64], &w.b1),
            initializer("W2", &[ACTIONS as i64, MLP_HIDDEN as i64], &w.w2),
            initializer("b2", &[ACTIONS as i64], &w.b2),
        ],
        input: vec![
            value_info("obs", &[1, OBS_DIM as i64]),
            value_info("h_in", &[1, HIDDEN as i64]),
            value_info("c_in", &[1, HIDDEN as i64]),
        ],
        output: vec![
            value_info("action", &[1, ACTIONS as i64]),
            value_info("h_out", &[1, HIDDEN as i64]),
            value_info("c_out", &[1, HIDDEN as i64]),
        ],
        doc_string: "unitree_rl_gym G1 walking policy (BSD-3), LSTM(47->64) unrolled, MLP 64->32->ELU->12".into(),
        ..Default::default()
    };
    let model = pb::ModelProto {
        ir_version: 7,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 13 }],
        producer_name: "cybo-execution".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        ..Default::default()
    };
    model.encode_to_vec()
}

fn onnx_err(e: impl std::fmt::Display) -> ExecError {
    ExecError::Onnx(e.to_string())
}

/// An ONNX leg policy with the I/O contract above, run with tract-onnx.
///
/// The model must take `obs` `[1,47]`, `h_in` `[1,64]`, `c_in` `[1,64]` (and, for
/// a gait-conditioned policy, `gait_id` `[1,1]`) and return `action` `[1,12]`,
/// `h_out`, `c_out`, in that order.
///
/// A step allocates no input tensors: the observation (and gait) tensors are
/// kept and overwritten in place once tract has dropped its references, and
/// the `h_out`, `c_out` tensors of one step are fed back as the next step's
/// `h_in`, `c_in` as they are (copied into [`TractPolicy::state`] only for
/// reading).
pub struct TractPolicy {
    plan: Arc<TypedSimplePlan>,
    state: TypedSimpleState,
    rec: LstmState,
    // position of each named input in the model's input list
    order: [usize; 3],
    gait_slot: Option<usize>,
    n_inputs: usize,
    obs_t: Arc<Tensor>,
    gait_t: Arc<Tensor>,
    // the recurrent state as tensors: last step's outputs, or `rec` made into tensors
    h_t: Option<TValue>,
    c_t: Option<TValue>,
}

impl std::fmt::Debug for TractPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TractPolicy")
            .field("inputs", &self.plan.model().inputs.len())
            .field("gait_input", &self.gait_slot.is_some())
            .finish()
    }
}

impl TractPolicy {
    /// Loads and optimises an ONNX model from its bytes.
    pub fn from_onnx_bytes(bytes: &[u8]) -> Result<Self> {
        let model = tract_onnx::onnx().model_for_read(&mut std::io::Cursor::new(bytes)).map_err(onnx_err)?;
        let names: Vec<String> =
            model.input_outlets().map_err(onnx_err)?.iter().map(|o| model.node(o.node).name.clone()).collect();
        let find = |n: &str| names.iter().position(|x| x == n);
        let slot =
            |n: &str| find(n).ok_or_else(|| ExecError::Onnx(format!("model has no input `{n}`; inputs: {names:?}")));
        let order = [slot("obs")?, slot("h_in")?, slot("c_in")?];
        let gait_slot = find(GAIT_INPUT);
        let n_inputs = names.len();
        let typed = model.into_optimized().map_err(onnx_err)?;
        let plan = TypedSimplePlan::new(typed).map_err(onnx_err)?;
        let state = TypedSimpleState::new(&plan).map_err(onnx_err)?;
        let obs_t = Arc::new(Tensor::zero::<f32>(&[1, OBS_DIM]).map_err(onnx_err)?);
        let gait_t = Arc::new(Tensor::zero::<f32>(&[1, 1]).map_err(onnx_err)?);
        Ok(Self {
            plan,
            state,
            rec: LstmState::zeros(),
            order,
            gait_slot,
            n_inputs,
            obs_t,
            gait_t,
            h_t: None,
            c_t: None,
        })
    }

    /// Writes `values` into the tensor behind `t`, in place when nobody else
    /// holds it (every step after the first), else into a fresh tensor.
    fn fill(t: &mut Arc<Tensor>, values: &[f32]) -> Result<TValue> {
        if Arc::get_mut(t).is_none() {
            *t = Arc::new(Tensor::zero::<f32>(t.shape()).map_err(onnx_err)?);
        }
        let tensor = Arc::get_mut(t).ok_or_else(|| ExecError::Onnx("input tensor still shared".into()))?;
        let mut view = tensor.try_as_plain_ram_mut().map_err(onnx_err)?;
        view.as_slice_mut::<f32>().map_err(onnx_err)?.copy_from_slice(values);
        Ok(TValue::from_const(Arc::clone(t)))
    }

    fn state_tensor(slot: &mut Option<TValue>, values: &[f32; HIDDEN]) -> Result<TValue> {
        match slot.take() {
            Some(t) => Ok(t),
            None => Ok(Tensor::from_shape(&[1, HIDDEN], values).map_err(onnx_err)?.into_tvalue()),
        }
    }

    /// The current recurrent state.
    pub fn state(&self) -> &LstmState {
        &self.rec
    }

    /// Overwrites the recurrent state.
    pub fn set_state(&mut self, s: LstmState) {
        self.rec = s;
        self.h_t = None;
        self.c_t = None;
    }

    /// One step of the model.
    pub fn forward(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        let obs_v = Self::fill(&mut self.obs_t, obs)?;
        let h_v = Self::state_tensor(&mut self.h_t, &self.rec.h)?;
        let c_v = Self::state_tensor(&mut self.c_t, &self.rec.c)?;
        let gait_v = match self.gait_slot {
            Some(_) => Some(Self::fill(&mut self.gait_t, &[gait.map(|g| f32::from(g.get())).unwrap_or(0.0)])?),
            None => None,
        };
        // every input is one of the four above (the constructor checked the names)
        let mut inputs: TVec<TValue> = TVec::with_capacity(self.n_inputs);
        for i in 0..self.n_inputs {
            let v = if i == self.order[0] {
                obs_v.clone()
            } else if i == self.order[1] {
                h_v.clone()
            } else if i == self.order[2] {
                c_v.clone()
            } else {
                gait_v.clone().ok_or_else(|| ExecError::Onnx(format!("unknown model input {i}")))?
            };
            inputs.push(v);
        }
        drop((obs_v, h_v, c_v, gait_v));
        let out = self.state.run(inputs).map_err(onnx_err)?;
        if out.len() < 3 {
            return Err(ExecError::Onnx(format!("expected 3 outputs, got {}", out.len())));
        }
        let read = |t: &TValue, dst: &mut [f32]| -> Result<()> {
            let v = t.to_plain_array_view::<f32>().map_err(onnx_err)?;
            let s = v.as_slice().ok_or_else(|| ExecError::Onnx("non-contiguous output".into()))?;
            if s.len() != dst.len() {
                return Err(ExecError::Onnx(format!("output of {} values, expected {}", s.len(), dst.len())));
            }
            dst.copy_from_slice(s);
            Ok(())
        };
        let mut action = [0.0f32; ACTIONS];
        read(&out[0], &mut action)?;
        read(&out[1], &mut self.rec.h)?;
        read(&out[2], &mut self.rec.c)?;
        let mut out = out.into_iter().skip(1);
        self.h_t = out.next();
        self.c_t = out.next();
        Ok(action)
    }
}

impl LegPolicy for TractPolicy {
    fn conditioning(&self) -> Conditioning {
        if self.gait_slot.is_some() { Conditioning::GaitInput } else { Conditioning::CommandProfile }
    }
    fn step(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        self.forward(obs, gait)
    }
    fn reset(&mut self) {
        self.set_state(LstmState::zeros());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights() -> PolicyWeights {
        let pt = std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../crates/cybo-g1/third_party/unitree/unitree_rl_gym/deploy/pre_train/g1/motion.pt"
        ))
        .unwrap();
        PolicyWeights::from_torchscript_zip(&pt).unwrap()
    }

    /// The export with a declared `gait_id` input that shifts every action by
    /// `0.001 × gait_id`, so a test can see the id arrive.
    fn with_gait_input(bytes: &[u8]) -> Vec<u8> {
        let mut m = pb::ModelProto::decode(bytes).unwrap();
        let g = m.graph.as_mut().unwrap();
        for n in &mut g.node {
            for o in &mut n.output {
                if o == "action" {
                    *o = "action_raw".into();
                }
            }
        }
        g.input.push(value_info(GAIT_INPUT, &[1, 1]));
        g.initializer.push(initializer("gait_scale", &[1, 1], &[0.001]));
        g.node.push(node("Mul", &[GAIT_INPUT, "gait_scale"], &["gait_shift"], vec![]));
        g.node.push(node("Add", &["action_raw", "gait_shift"], &["action"], vec![]));
        m.encode_to_vec()
    }

    #[test]
    fn a_declared_gait_input_is_detected_and_fed() {
        let w = weights();
        let plain = export_policy_onnx(&w);
        let mut a = TractPolicy::from_onnx_bytes(&plain).unwrap();
        assert_eq!(a.conditioning(), Conditioning::CommandProfile);
        let mut b = TractPolicy::from_onnx_bytes(&with_gait_input(&plain)).unwrap();
        assert_eq!(b.conditioning(), Conditioning::GaitInput);
        let obs = [0.1f32; OBS_DIM];
        let base = a.forward(&obs, None).unwrap();
        let carry = GaitId::parse("gait", 4).unwrap();
        let shifted = b.forward(&obs, Some(carry)).unwrap();
        for j in 0..ACTIONS {
            assert!((shifted[j] - base[j] - 0.004).abs() < 1e-5, "{j}: {} vs {}", shifted[j], base[j]);
        }
    }

    #[test]
    fn a_model_without_the_contract_inputs_is_refused() {
        let mut m = pb::ModelProto::decode(export_policy_onnx(&weights()).as_slice()).unwrap();
        if let Some(g) = m.graph.as_mut() {
            g.input[1].name = "hidden".into();
            for n in &mut g.node {
                for i in &mut n.input {
                    if i == "h_in" {
                        *i = "hidden".into();
                    }
                }
            }
        }
        let err = TractPolicy::from_onnx_bytes(&m.encode_to_vec()).unwrap_err();
        assert!(err.to_string().contains("h_in"), "{err}");
        assert!(matches!(TractPolicy::from_onnx_bytes(b"junk"), Err(ExecError::Onnx(_))));
    }
}
