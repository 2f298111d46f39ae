//! The PCG network in burn (spec `predictor.md` §3): three ReLU embeddings with explicit dropout
//! masks, a PyTorch-layout `LSTMCell` (192 → 128, gates i, f, g, o), and the 5-parameter
//! bivariate-Gaussian head. Field names follow the PyTorch `state_dict`, so burn-store loads the
//! published safetensors directly (the PyTorch adapter transposes the `Linear` weights; the cell
//! keeps PyTorch's `[4·128, in]` layout).
//!
//! Dropout is never implicit: the caller passes masks (or none), which gives the `off` / `on` /
//! `seeded` inference modes and seedable training alike.

use std::path::Path;

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor, TensorData};

use crate::weights::{EMB, GATES, HID, INPUT, OUT, Params, X};

/// Network hyper-parameters (the authors' `config.pkl`; identical for PCG and UAW-PCG).
#[derive(Config, Debug)]
pub struct PcgConfig {
    #[config(default = 2)]
    pub input_size: usize,
    #[config(default = 64)]
    pub embedding_size: usize,
    #[config(default = 128)]
    pub rnn_size: usize,
    #[config(default = 5)]
    pub output_size: usize,
    #[config(default = 8)]
    pub num_sector: usize,
    /// Dropout probability of the three embeddings.
    #[config(default = 0.5)]
    pub dropout: f64,
}

/// PyTorch `nn.LSTMCell`: `z = W_ih x + b_ih + W_hh h + b_hh`, rows in gate order i, f, g, o.
#[derive(Module, Debug)]
pub struct LstmCell {
    pub weight_ih: Param<Tensor<2>>,
    pub weight_hh: Param<Tensor<2>>,
    pub bias_ih: Param<Tensor<1>>,
    pub bias_hh: Param<Tensor<1>>,
}

impl LstmCell {
    /// One step: `(h', c')` for input `x [n, 192]` and state `(h, c) [n, 128]`.
    pub fn forward(&self, x: Tensor<2>, h: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let zi = x.matmul(self.weight_ih.val().transpose()) + self.bias_ih.val().unsqueeze::<2>();
        let zh = h.matmul(self.weight_hh.val().transpose()) + self.bias_hh.val().unsqueeze::<2>();
        let z = zi + zh;
        let hid = c.dims()[1];
        let i = sigmoid(z.clone().narrow(1, 0, hid));
        let f = sigmoid(z.clone().narrow(1, hid, hid));
        let g = z.clone().narrow(1, 2 * hid, hid).tanh();
        let o = sigmoid(z.narrow(1, 3 * hid, hid));
        let c2 = f * c + i * g;
        let h2 = o * c2.clone().tanh();
        (h2, c2)
    }
}

/// The PCG / UAW-PCG network (`CollisionGridModel`, method 4).
#[derive(Module, Debug)]
pub struct PcgModel {
    pub cell: LstmCell,
    pub input_embedding_layer: Linear,
    pub tensor_embedding_layer: Linear,
    pub tensor_embedding_layer_veh: Linear,
    pub output_layer: Linear,
}

impl PcgConfig {
    /// PyTorch default initialisation: Linear U(±1/√fan_in) (burn's default Kaiming-uniform with
    /// gain 1/√3 is exactly that), LSTM U(±1/√128).
    pub fn init(&self, device: &Device) -> PcgModel {
        let k = 1.0 / (self.rnn_size as f64).sqrt();
        let u = Initializer::Uniform { min: -k, max: k };
        let x = 3 * self.embedding_size;
        let g = 4 * self.rnn_size;
        PcgModel {
            cell: LstmCell {
                weight_ih: u.init_with([g, x], Some(x), Some(g), device),
                weight_hh: u.init_with([g, self.rnn_size], Some(self.rnn_size), Some(g), device),
                bias_ih: u.init_with([g], Some(x), Some(g), device),
                bias_hh: u.init_with([g], Some(self.rnn_size), Some(g), device),
            },
            input_embedding_layer: LinearConfig::new(self.input_size, self.embedding_size).init(device),
            tensor_embedding_layer: LinearConfig::new(self.num_sector, self.embedding_size).init(device),
            tensor_embedding_layer_veh: LinearConfig::new(self.num_sector, self.embedding_size).init(device),
            output_layer: LinearConfig::new(self.rnn_size, self.output_size).init(device),
        }
    }
}

/// Dropout masks of one step, already scaled (0 or 1/(1−p)), each `[n, 64]`, order e_pos, e_ped, e_veh.
pub type Masks = [Tensor<2>; 3];

impl PcgModel {
    /// One step for `n` rows: displacement `d [n,2]`, grids `[n,8]`, state `(h, c)`.
    /// Returns the raw output `[n,5]` `(μx, μy, s_x, s_y, r)` and the new state.
    pub fn step(
        &self,
        d: Tensor<2>,
        g_ped: Tensor<2>,
        g_veh: Tensor<2>,
        h: Tensor<2>,
        c: Tensor<2>,
        masks: Option<Masks>,
    ) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
        let mut e = [
            relu(self.input_embedding_layer.forward(d)),
            relu(self.tensor_embedding_layer.forward(g_ped)),
            relu(self.tensor_embedding_layer_veh.forward(g_veh)),
        ];
        if let Some(m) = masks {
            for (e, m) in e.iter_mut().zip(m) {
                *e = e.clone() * m;
            }
        }
        let x = Tensor::cat(e.to_vec(), 1);
        let (h2, c2) = self.cell.forward(x, h, c);
        let o = self.output_layer.forward(h2.clone());
        (o, h2, c2)
    }

    /// The model from PyTorch-layout parameters.
    pub fn from_params(p: &Params, device: &Device) -> PcgModel {
        let t2 = |v: &Vec<f32>, shape: [usize; 2]| Param::from_tensor(Tensor::<2>::from_data(TensorData::new(v.clone(), shape), device));
        let t1 = |v: &Vec<f32>| Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), device));
        // burn's Linear stores [d_input, d_output]: transpose PyTorch's [out, in].
        let lin = |w: &Vec<f32>, b: &Vec<f32>, d_in: usize, d_out: usize| {
            let mut wt = vec![0.0f32; w.len()];
            for o in 0..d_out {
                for i in 0..d_in {
                    wt[i * d_out + o] = w[o * d_in + i];
                }
            }
            Linear { weight: t2(&wt, [d_in, d_out]), bias: Some(t1(b)) }
        };
        PcgModel {
            cell: LstmCell {
                weight_ih: t2(&p.weight_ih, [GATES, X]),
                weight_hh: t2(&p.weight_hh, [GATES, HID]),
                bias_ih: t1(&p.bias_ih),
                bias_hh: t1(&p.bias_hh),
            },
            input_embedding_layer: lin(&p.in_w, &p.in_b, INPUT, EMB),
            tensor_embedding_layer: lin(&p.ped_w, &p.ped_b, 8, EMB),
            tensor_embedding_layer_veh: lin(&p.veh_w, &p.veh_b, 8, EMB),
            output_layer: lin(&p.out_w, &p.out_b, HID, OUT),
        }
    }

    /// The PyTorch-layout parameters of this model (for saving and for the fast path), marked
    /// as trained with dropout.
    pub fn to_params(&self) -> Params {
        let v2 = |t: &Param<Tensor<2>>| t.val().into_data().try_into_vec::<f32>().expect("f32 tensor");
        let v1 = |t: &Param<Tensor<1>>| t.val().into_data().try_into_vec::<f32>().expect("f32 tensor");
        let lin = |l: &Linear| {
            let [d_in, d_out] = l.weight.val().dims();
            let w = v2(&l.weight);
            let mut wt = vec![0.0f32; w.len()];
            for i in 0..d_in {
                for o in 0..d_out {
                    wt[o * d_in + i] = w[i * d_out + o];
                }
            }
            (wt, v1(l.bias.as_ref().expect("bias")))
        };
        let (in_w, in_b) = lin(&self.input_embedding_layer);
        let (ped_w, ped_b) = lin(&self.tensor_embedding_layer);
        let (veh_w, veh_b) = lin(&self.tensor_embedding_layer_veh);
        let (out_w, out_b) = lin(&self.output_layer);
        Params {
            weight_ih: v2(&self.cell.weight_ih),
            weight_hh: v2(&self.cell.weight_hh),
            bias_ih: v1(&self.cell.bias_ih),
            bias_hh: v1(&self.cell.bias_hh),
            in_w,
            in_b,
            ped_w,
            ped_b,
            veh_w,
            veh_b,
            out_w,
            out_b,
            // The module does not know how it was trained; the trainer sets this.
            trained_with_dropout: true,
        }
    }

    /// Loads PyTorch-named safetensors (the published `<name>.safetensors`) with burn-store.
    pub fn load_safetensors(path: &Path, device: &Device) -> anyhow::Result<PcgModel> {
        use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};
        let mut model = PcgConfig::new().init(device);
        let mut store = SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter);
        let result = model.load_from(&mut store).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        if !result.missing.is_empty() {
            anyhow::bail!("{}: tensors missing for {:?}", path.display(), result.missing);
        }
        Ok(model)
    }
}

/// Per-entry loss terms of raw outputs `o [n,5]` against target displacements `y [n,2]`
/// (spec §5.1): `(nll, md)`, each `[n]`, with `nll = −log(max(pdf, 1e-20))` and `md` the
/// Mahalanobis distance (not squared).
pub fn loss_terms(o: Tensor<2>, y: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
    let mux = o.clone().narrow(1, 0, 1);
    let muy = o.clone().narrow(1, 1, 1);
    let sx = o.clone().narrow(1, 2, 1).exp();
    let sy = o.clone().narrow(1, 3, 1).exp();
    let rho = o.narrow(1, 4, 1).tanh();
    let dx = y.clone().narrow(1, 0, 1) - mux;
    let dy = y.narrow(1, 1, 1) - muy;
    let sxsy = sx.clone() * sy.clone();
    let z = (dx.clone() / sx).square() + (dy.clone() / sy).square() - (rho.clone() * dx * dy / sxsy.clone()).mul_scalar(2.0);
    let neg_rho = rho.square().neg().add_scalar(1.0);
    let pdf = (z.clone() / neg_rho.clone().mul_scalar(-2.0)).exp() / (sxsy * neg_rho.clone().sqrt()).mul_scalar(2.0 * std::f64::consts::PI);
    let nll = pdf.clamp_min(1e-20).log().neg();
    let md = (z / neg_rho).clamp_min(1e-12).sqrt();
    (nll.flatten::<1>(0, 1), md.flatten::<1>(0, 1))
}
