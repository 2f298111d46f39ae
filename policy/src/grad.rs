//! PyTorch `clip_grad_norm_` over ALL parameters (spec §4.5): burn's
//! `GradientClippingConfig::Norm` clips each tensor on its own, which is not what PPO here does.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    total: f64,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let v = g.square().sum().into_data().try_into_vec::<f32>().expect("f32 grad");
            self.total += v[0] as f64;
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    scale: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.scale));
        }
    }
}

/// The global L2 norm of the gradients of `module`'s parameters.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f32 {
    let mut v = SquaredNorm { grads, total: 0.0 };
    module.visit(&mut v);
    v.total.sqrt() as f32
}

/// Scales every gradient by `min(1, max_norm / (‖g‖ + 1e-6))` with ‖g‖ the global L2 norm over
/// all of `module`'s parameters; returns ‖g‖ before clipping (what PyTorch returns, for logs).
pub fn global_grad_norm_clip<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    let total = global_grad_norm(module, grads);
    let scale = (max_norm as f64 / (total as f64 + 1e-6)).min(1.0) as f32;
    if scale < 1.0 {
        module.visit(&mut Scale { grads, scale });
    }
    total
}
