//! The same walking policy as an ONNX graph, written by us from the raw
//! weights, and run with tract-onnx.
//!
//! The graph is one step of an ONNX `LSTM` (opset 13) and the MLP head,
//! with the recurrent state explicit (inputs and outputs of the graph):
//!
//! ```text
//! inputs  obs [1,47], h_in [1,64], c_in [1,64]
//! x      = Max(Concat(obs, h_in), f32::MIN)        [1,111]   (see below)
//! _, h_n, c_n = LSTM(x[None], W, R = 0, B, initial_h omitted, c_in[None])
//!                                                  W = [W_ih | W_hh], gates i, o, f, c
//! h_out, c_out = Squeeze(h_n), Squeeze(c_n)        [1,64]
//! z      = Gemm(h_out, W1, b1)                     [1,32]
//! action = Gemm(Max(Min(Exp(z) − 1, 0), z), W2, b2)  [1,12]
//! outputs action, h_out, c_out
//! ```
//!
//! tract's cost is mostly per node (a few hundred ns of bookkeeping and
//! allocation each, more than most of these ops compute), so the graph is
//! shaped for tract's fusions:
//!
//! - tract imports an `LSTM` without peepholes as its fused `LstmEpilogue`
//!   (all gate activations and the cell and hidden updates in one node) after
//!   the gate products, and inlines the one-step loop when the state is fed
//!   from outside, as here. That replaces the Sigmoid, four Slices and five
//!   elementwise nodes of the cell written out by hand (the previous export).
//! - The previous hidden state enters through `x = [obs, h_in]` and the fused
//!   matrix `[W_ih | W_hh]`, with `R` zero and `initial_h` omitted (zero): tract
//!   folds the constant recurrent product away, leaving one 256×111 product
//!   (with the bias `b_ih + b_hh` fused in) instead of a 47- and a 64-wide one
//!   plus their sum. The gate sums are the same; `R` costs 64 KiB of zeros in
//!   the file. The `Max` with `f32::MIN` is the identity on every value but
//!   −∞ (which it lifts to `f32::MIN`; a NaN observation is refused before it
//!   gets here, by `build_observation`): it keeps tract's declutter pass from
//!   pushing the `Concat` into the product, which would split it into a 47-
//!   and a 64-wide one again.
//! - `ELU(z) = Max(Min(e^z − 1, 0), z)` (α = 1), which tract runs as an exp
//!   and one fused elementwise chain (`OptBinChain`) instead of its
//!   compare/select expansion of `Elu`. tract folds a run of binary ops into
//!   one chain only while each takes the previous result as its first
//!   operand, hence `z` last. For z > 0, `e^z − 1 > 0` and the `Min` gives 0;
//!   for z ≤ 0, `e^z − 1 ≥ z`. A z past e^z's range gives +∞ − 1, which the
//!   `Min` takes to 0, so the form is exact there too, and ELU(−∞) = −1. It
//!   replaced `Relu(e^min(z,0) − 1 − z) + z` (one node more, 5–6 % of a step;
//!   `tests/peers/README.md`), whose one advantage, carrying a NaN z through
//!   where tract's `Min`/`Max` return the other operand, cannot come into
//!   play: a NaN observation is refused by `build_observation`, the weights
//!   are checked finite at load, and a NaN in `h_in` or `c_in` already comes
//!   out finite from the `Max` fence and the fused cell (so, unlike the native
//!   path, this graph does not carry a NaN state through to the action).
//!
//! The LSTM's tanh of the g gate is tract's tanh kernel, where the native path
//! computes `2σ(2g) − 1`; the agreement tests hold both paths to the
//! reference within 1e-5 (measured: native vs tract 1.6e-6 over the fixture).
//! NaN inputs are refused by `build_observation`, and the walking controller
//! refuses a non-finite action.
//!
//! The committed file `services/execution/data/g1_motion_policy.onnx` is what
//! [`export_policy_onnx`] writes for `motion.pt`; a test keeps the two equal.

use crate::error::{LocoError, Result};
use crate::gait::GaitId;
use crate::policy::{
    ACTIONS, Conditioning, FUSED_IN, GATES, HIDDEN, LegPolicy, LstmState, MLP_HIDDEN, OBS_DIM, PolicyWeights,
};
use prost::Message;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

/// Name of the optional gait input a gait-conditioned policy declares
/// (a `[1, 1]` float holding the gait id).
pub const GAIT_INPUT: &str = "gait_id";

const FLOAT: i32 = 1; // TensorProto.DataType.FLOAT
const INT64: i32 = 7; // TensorProto.DataType.INT64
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

fn int64_initializer(name: &str, data: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_owned(),
        dims: vec![data.len() as i64],
        data_type: INT64,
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

/// `rows` (a gate matrix or bias, gates in PyTorch's order i, f, g, o)
/// reordered to the ONNX LSTM's i, o, f, c (c being PyTorch's g).
fn onnx_gate_order(rows: &[f32]) -> Vec<f32> {
    let per_gate = rows.len() / 4;
    [0, 3, 1, 2].iter().flat_map(|g| rows[g * per_gate..(g + 1) * per_gate].iter().copied()).collect()
}

/// Writes the ONNX model (bytes of a `ModelProto`) of the policy.
pub fn export_policy_onnx(w: &PolicyWeights) -> Vec<u8> {
    // B = [Wb | Rb]; tract adds the two halves once, at load
    let mut bias = onnx_gate_order(&w.b_ih);
    bias.extend(onnx_gate_order(&w.b_hh));
    let nodes = vec![
        node("Concat", &["obs", "h_in"], &["x_cat"], vec![attr_int("axis", 1)]),
        // identity but at −∞; keeps tract from splitting the gate product (module doc)
        node("Max", &["x_cat", "lowest"], &["x_kept"], vec![]),
        node("Unsqueeze", &["x_kept", "axis0"], &["x"], vec![]),
        node("Unsqueeze", &["c_in", "axis0"], &["c0"], vec![]),
        // inputs X, W, R, B, sequence_lens (none), initial_h (none: zero), initial_c;
        // outputs Y (unused), Y_h, Y_c
        node(
            "LSTM",
            &["x", "W", "R", "B", "", "", "c0"],
            &["", "h_n", "c_n"],
            vec![attr_int("hidden_size", HIDDEN as i64)],
        ),
        node("Squeeze", &["h_n", "axis0"], &["h_out"], vec![]),
        node("Squeeze", &["c_n", "axis0"], &["c_out"], vec![]),
        node("Gemm", &["h_out", "W1", "b1"], &["z1"], vec![attr_int("transB", 1)]),
        // ELU(z) = Max(Min(e^z − 1, 0), z), the previous result first in each
        // binary op so that the −1, Min, Max run is one chain (module doc)
        node("Exp", &["z1"], &["exp_z"], vec![]),
        node("Sub", &["exp_z", "one"], &["expm1_z"], vec![]),
        node("Min", &["expm1_z", "zero"], &["elu_neg"], vec![]),
        node("Max", &["elu_neg", "z1"], &["a1"], vec![]),
        node("Gemm", &["a1", "W2", "b2"], &["action"], vec![attr_int("transB", 1)]),
    ];
    let graph = pb::GraphProto {
        name: "g1_motion_policy".into(),
        node: nodes,
        initializer: vec![
            initializer("W", &[1, GATES as i64, FUSED_IN as i64], &onnx_gate_order(&w.fused_gate_matrix())),
            initializer("R", &[1, GATES as i64, HIDDEN as i64], &[0.0; GATES * HIDDEN]),
            initializer("B", &[1, 2 * GATES as i64], &bias),
            initializer("W1", &[MLP_HIDDEN as i64, HIDDEN as i64], &w.w1),
            initializer("b1", &[MLP_HIDDEN as i64], &w.b1),
            initializer("W2", &[ACTIONS as i64, MLP_HIDDEN as i64], &w.w2),
            initializer("b2", &[ACTIONS as i64], &w.b2),
            initializer("zero", &[1], &[0.0]),
            initializer("lowest", &[1], &[f32::MIN]),
            initializer("one", &[1], &[1.0]),
            int64_initializer("axis0", &[0]),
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
        doc_string: "unitree_rl_gym G1 walking policy (BSD-3), LSTM(47->64) one step, MLP 64->32->ELU->12".into(),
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

fn onnx_err(e: impl std::fmt::Display) -> LocoError {
    LocoError::Onnx(e.to_string())
}

/// An ONNX leg policy with the I/O contract above, run with tract-onnx.
///
/// The model must take `obs` `[1,47]`, `h_in` `[1,64]`, `c_in` `[1,64]` (and, for
/// a gait-conditioned policy, `gait_id` `[1,1]`) and no other input, and return
/// `action` (12 values), `h_out` `[1,64]`, `c_out` `[1,64]`, in that order. The
/// input shapes are pinned to these at load (a model declaring a symbolic batch
/// gets batch 1; one that cannot take them is refused there, not at its first
/// step).
///
/// The model is typed, decluttered (`TypedModel::declutter`) and then
/// optimised (`TypedModel::optimize`, the codegen pass), which is what
/// `into_optimized` does. The declutter pass is what inlines the export's
/// one-step `LSTM` loop (without it the LSTM runs as a `Scan` with a plan of
/// its own, over 20 µs a step on the development host) and folds away its
/// zero recurrent product. With the export's `Max` fence (see the module doc)
/// it leaves 3 matrix products: the declutter pass pushes a `Concat` feeding
/// a product down into it, and a gate `Split` up through it, and the previous
/// export, a Concat, one gate Gemm and a Split, fanned out there into 10.
///
/// A step allocates no input tensors: the observation (and gait) tensors are
/// kept and overwritten in place once tract has dropped its references, and
/// the `h_out`, `c_out` tensors of one step are fed back as the next step's
/// `h_in`, `c_in` as they are (copied into [`TractPolicy::state`] only for
/// reading). The step writes the inputs straight into the plan's source slots
/// and runs it (`set_value` + `exec`): their shapes were checked against the
/// pinned input facts once at load, so tract's per-step input checks and
/// output vector are skipped.
pub struct TractPolicy {
    state: TypedSimpleState,
    rec: LstmState,
    // source node of `obs`, `h_in`, `c_in` in the plan
    src: [usize; 3],
    gait_src: Option<usize>,
    obs_t: Arc<Tensor>,
    gait_t: Arc<Tensor>,
    // the recurrent state as tensors: last step's outputs, or `rec` made into tensors
    h_t: Option<TValue>,
    c_t: Option<TValue>,
}

impl std::fmt::Debug for TractPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TractPolicy")
            .field("inputs", &self.state.model().inputs.len())
            .field("gait_input", &self.gait_src.is_some())
            .finish()
    }
}

/// Whether `fact` is a concrete f32 tensor of shape `dims`.
fn is_f32_of_shape(fact: &TypedFact, dims: &[usize]) -> bool {
    fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(dims)
}

impl TractPolicy {
    /// Loads and optimises an ONNX model from its bytes.
    pub fn from_onnx_bytes(bytes: &[u8]) -> Result<Self> {
        let mut model = tract_onnx::onnx().model_for_read(&mut std::io::Cursor::new(bytes)).map_err(onnx_err)?;
        let names: Vec<String> =
            model.input_outlets().map_err(onnx_err)?.iter().map(|o| model.node(o.node).name.clone()).collect();
        let find = |n: &str| names.iter().position(|x| x == n);
        let slot =
            |n: &str| find(n).ok_or_else(|| LocoError::Onnx(format!("model has no input `{n}`; inputs: {names:?}")));
        let order = [slot("obs")?, slot("h_in")?, slot("c_in")?];
        let gait_slot = find(GAIT_INPUT);
        if let Some(extra) = (0..names.len()).find(|i| !order.contains(i) && gait_slot != Some(*i)) {
            return Err(LocoError::Onnx(format!("model input `{}` is not part of the policy contract", names[extra])));
        }
        let mut shapes = vec![(order[0], [1, OBS_DIM]), (order[1], [1, HIDDEN]), (order[2], [1, HIDDEN])];
        shapes.extend(gait_slot.map(|g| (g, [1, 1])));
        for &(ix, dims) in &shapes {
            let declared = model.input_fact(ix).map_err(onnx_err)?;
            let contract = Tensor::zero::<f32>(&dims).map_err(onnx_err)?;
            let dt_ok = declared.datum_type.concretize().is_none_or(|dt| dt == f32::datum_type());
            if !dt_ok || !declared.shape.matches(&contract, None).map_err(onnx_err)? {
                return Err(LocoError::Onnx(format!(
                    "model input `{}` is declared {}, the policy contract has {dims:?} f32",
                    names[ix],
                    declared.format_dt_shape()
                )));
            }
            model.set_input_fact(ix, InferenceFact::dt_shape(f32::datum_type(), dims)).map_err(onnx_err)?;
        }
        let mut typed = model.into_typed().map_err(onnx_err)?;
        typed.declutter().map_err(onnx_err)?;
        typed.optimize().map_err(onnx_err)?;
        if typed.outputs.len() < 3 {
            return Err(LocoError::Onnx(format!("expected 3 outputs, got {}", typed.outputs.len())));
        }
        for (ix, name) in [(1, "h_out"), (2, "c_out")] {
            let fact = typed.output_fact(ix).map_err(onnx_err)?;
            if !is_f32_of_shape(fact, &[1, HIDDEN]) {
                return Err(LocoError::Onnx(format!("output {ix} (`{name}`) is {fact:?}, expected 1,{HIDDEN},F32")));
            }
        }
        let plan = TypedSimplePlan::new(typed).map_err(onnx_err)?;
        let sources: Vec<usize> = plan.model().input_outlets().map_err(onnx_err)?.iter().map(|o| o.node).collect();
        let mut state = TypedSimpleState::new(&plan).map_err(onnx_err)?;
        // Check the contract's tensors against the pinned input facts once (this
        // also sizes the state's value table, which `set_value` writes into).
        for &(ix, dims) in &shapes {
            state.set_input(ix, Tensor::zero::<f32>(&dims).map_err(onnx_err)?.into_tvalue()).map_err(onnx_err)?;
        }
        state.reset_turn().map_err(onnx_err)?;
        let obs_t = Arc::new(Tensor::zero::<f32>(&[1, OBS_DIM]).map_err(onnx_err)?);
        let gait_t = Arc::new(Tensor::zero::<f32>(&[1, 1]).map_err(onnx_err)?);
        Ok(Self {
            state,
            rec: LstmState::zeros(),
            src: order.map(|ix| sources[ix]),
            gait_src: gait_slot.map(|ix| sources[ix]),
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
        let tensor = Arc::get_mut(t).ok_or_else(|| LocoError::Onnx("input tensor still shared".into()))?;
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
        let step = self.run_plan(obs, gait);
        // drop tract's references to this step's values whatever happened, so
        // the input tensors are ours alone again for the next step
        let reset = self.state.reset_turn().map_err(onnx_err);
        let action = step?;
        reset?;
        Ok(action)
    }

    fn run_plan(&mut self, obs: &[f32; OBS_DIM], gait: Option<GaitId>) -> Result<[f32; ACTIONS]> {
        if self.state.turn_state.values.len() != self.state.model().nodes.len() {
            return Err(LocoError::Onnx("tract state has no value table".into()));
        }
        let obs_v = Self::fill(&mut self.obs_t, obs)?;
        self.state.set_value(self.src[0], obs_v).map_err(onnx_err)?;
        let h_v = Self::state_tensor(&mut self.h_t, &self.rec.h)?;
        self.state.set_value(self.src[1], h_v).map_err(onnx_err)?;
        let c_v = Self::state_tensor(&mut self.c_t, &self.rec.c)?;
        self.state.set_value(self.src[2], c_v).map_err(onnx_err)?;
        if let Some(node) = self.gait_src {
            let g = Self::fill(&mut self.gait_t, &[gait.map(|g| f32::from(g.get())).unwrap_or(0.0)])?;
            self.state.set_value(node, g).map_err(onnx_err)?;
        }
        self.state.exec().map_err(onnx_err)?;
        let read = |t: &TValue, dst: &mut [f32]| -> Result<()> {
            let view = t.try_as_plain_ram().map_err(onnx_err)?;
            let s = view.as_slice::<f32>().map_err(onnx_err)?;
            if s.len() != dst.len() {
                return Err(LocoError::Onnx(format!("output of {} values, expected {}", s.len(), dst.len())));
            }
            dst.copy_from_slice(s);
            Ok(())
        };
        let mut action = [0.0f32; ACTIONS];
        read(self.state.output(0).map_err(onnx_err)?, &mut action)?;
        let h = self.state.output(1).map_err(onnx_err)?;
        read(h, &mut self.rec.h)?;
        self.h_t = Some(h.clone());
        let c = self.state.output(2).map_err(onnx_err)?;
        read(c, &mut self.rec.c)?;
        self.c_t = Some(c.clone());
        Ok(action)
    }
}

impl LegPolicy for TractPolicy {
    fn conditioning(&self) -> Conditioning {
        if self.gait_src.is_some() { Conditioning::GaitInput } else { Conditioning::CommandProfile }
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
        PolicyWeights::from_torchscript_zip(cybo_g1::policy_motion_pt()).unwrap()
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
    fn gates_go_to_the_onnx_order() {
        let rows: Vec<f32> = (0..8).map(|v| v as f32).collect();
        assert_eq!(onnx_gate_order(&rows), [0.0, 1.0, 6.0, 7.0, 2.0, 3.0, 4.0, 5.0]);
    }

    /// The gate product stays one matrix product (see [`TractPolicy`]): 3 in all.
    #[test]
    fn the_gate_gemm_is_not_fanned_out() {
        let p = TractPolicy::from_onnx_bytes(&export_policy_onnx(&weights())).unwrap();
        let model = p.state.model();
        let products = model.nodes().iter().filter(|n| n.op.name() == "OptMatMul").count();
        assert_eq!(products, 3, "{model}");
    }

    /// The LSTM step runs as tract's fused cell, the ELU's tail as one
    /// elementwise chain (see the module doc): 12 computing nodes in all.
    #[test]
    fn the_cell_and_the_elu_are_fused() {
        let p = TractPolicy::from_onnx_bytes(&export_policy_onnx(&weights())).unwrap();
        let model = p.state.model();
        let ops: Vec<String> = model.nodes().iter().map(|n| n.op.name().to_string()).collect();
        assert_eq!(ops.iter().filter(|n| *n == "LstmEpilogue").count(), 1, "{model}");
        assert!(!ops.iter().any(|n| n == "Scan" || n == "Slice" || n == "Sigmoid"), "{model}");
        let chains: Vec<&String> = ops.iter().filter(|n| n.starts_with("OptBinChain")).collect();
        assert_eq!(chains, ["OptBinChain(Sub+Min+Max)"], "{model}");
        let computing = ops.iter().filter(|n| *n != "Const" && *n != "Source").count();
        assert_eq!(computing, 12, "{model}");
    }

    /// A model declaring a symbolic batch runs with batch 1, as the export does.
    #[test]
    fn a_symbolic_batch_is_pinned_to_one() {
        use pb::tensor_shape_proto::dimension::Value;
        let plain = export_policy_onnx(&weights());
        let mut m = pb::ModelProto::decode(plain.as_slice()).unwrap();
        if let Some(g) = m.graph.as_mut() {
            for v in g.input.iter_mut().chain(g.output.iter_mut()) {
                if let Some(pb::type_proto::Value::TensorType(t)) = v.r#type.as_mut().and_then(|t| t.value.as_mut()) {
                    t.shape.as_mut().unwrap().dim[0].value = Some(Value::DimParam("N".into()));
                }
            }
        }
        let mut a = TractPolicy::from_onnx_bytes(&plain).unwrap();
        let mut b = TractPolicy::from_onnx_bytes(&m.encode_to_vec()).unwrap();
        for k in 0..5 {
            let obs = [0.05 * k as f32; OBS_DIM];
            assert_eq!(a.forward(&obs, None).unwrap(), b.forward(&obs, None).unwrap());
        }
    }

    #[test]
    fn a_model_declaring_other_input_shapes_is_refused() {
        let mut m = pb::ModelProto::decode(export_policy_onnx(&weights()).as_slice()).unwrap();
        m.graph.as_mut().unwrap().input[0] = value_info("obs", &[1, OBS_DIM as i64 + 1]);
        let err = TractPolicy::from_onnx_bytes(&m.encode_to_vec()).unwrap_err();
        assert!(err.to_string().contains("model input `obs` is declared 1,48,F32"), "{err}");
    }

    #[test]
    fn a_model_with_an_input_outside_the_contract_is_refused() {
        let mut m = pb::ModelProto::decode(export_policy_onnx(&weights()).as_slice()).unwrap();
        m.graph.as_mut().unwrap().input.push(value_info("bias_in", &[1, 1]));
        let err = TractPolicy::from_onnx_bytes(&m.encode_to_vec()).unwrap_err();
        assert!(err.to_string().contains("`bias_in` is not part of the policy contract"), "{err}");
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
        assert!(matches!(TractPolicy::from_onnx_bytes(b"junk"), Err(LocoError::Onnx(_))));
    }
}
