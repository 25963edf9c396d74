//! Module parameters as one flat vector with a named layout, and back.
//!
//! The optimizer, gradient clipping, checkpoints and the f32 rollout networks all work on this
//! flat copy; Burn sees it only when the update builds its autodiff module.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use burn::tensor::Gradients;

/// Where one parameter tensor sits in the flat vector.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamSlot {
    /// Checkpoint name, e.g. `actor.0.weight`.
    pub name: String,
    /// Dimensions (Burn's `Linear` weight is `[d_in, d_out]`).
    pub shape: Vec<usize>,
    /// First index in the flat vector.
    pub offset: usize,
}

impl ParamSlot {
    /// Number of scalars.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True for a zero-sized tensor.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index range in the flat vector.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// Every float parameter of a module, flat, in the module's visiting order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ParamStore {
    /// The layout: one slot per parameter tensor.
    pub slots: Vec<ParamSlot>,
    /// All values, slot after slot.
    pub values: Vec<f32>,
}

/// Burn's module path (`actor.layers.0.weight`) → the checkpoint name (`actor.0.weight`).
fn checkpoint_name(path: &[String]) -> String {
    let parts: Vec<&str> = path
        .iter()
        .map(String::as_str)
        .filter(|p| *p != "layers")
        .collect();
    parts.join(".")
}

/// Walks a module's float parameters with their paths, handing each over flattened: its value,
/// or with `grads` set, its gradient (zeros where the loss does not reach it).
struct Walk<'g, F: FnMut(&[String], Tensor<1>, Vec<usize>)> {
    path: Vec<String>,
    grads: Option<&'g Gradients>,
    f: F,
}

impl<F: FnMut(&[String], Tensor<1>, Vec<usize>)> ModuleVisitor for Walk<'_, F> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let n: usize = shape.iter().product();
        // The gradient belongs to the parameter's own node: take it before reshaping.
        let t = match self.grads {
            None => t,
            Some(g) => t.grad(g).unwrap_or_else(|| t.inner().zeros_like()),
        };
        (self.f)(&self.path, t.reshape([n]), shape);
    }
}

impl ParamStore {
    /// The parameter values of `module`.
    pub fn from_module<M: Module>(module: &M) -> Self {
        let mut slots = Vec::new();
        let mut parts = Vec::new();
        let mut offset = 0;
        module.visit(&mut Walk {
            path: Vec::new(),
            grads: None,
            f: |path: &[String], t: Tensor<1>, shape: Vec<usize>| {
                let slot = ParamSlot {
                    name: checkpoint_name(path),
                    shape,
                    offset,
                };
                offset += slot.len();
                slots.push(slot);
                parts.push(t);
            },
        });
        let values = flatten(parts);
        Self { slots, values }
    }

    /// The gradients of `module`'s parameters in `grads`, flat in store order (one device
    /// read for all of them); a parameter the loss does not reach gets zeros.
    pub fn grads_of<M: Module>(module: &M, grads: &Gradients) -> Vec<f32> {
        let mut parts = Vec::new();
        module.visit(&mut Walk {
            path: Vec::new(),
            grads: Some(grads),
            f: |_: &[String], t: Tensor<1>, _: Vec<usize>| parts.push(t),
        });
        flatten(parts)
    }

    /// Total number of scalars.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// True when there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// A parameter's slot by checkpoint name.
    pub fn slot(&self, name: &str) -> Option<&ParamSlot> {
        self.slots.iter().find(|s| s.name == name)
    }

    /// A parameter's values by checkpoint name.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.slot(name).map(|s| &self.values[s.range()])
    }

    /// A parameter's values with its shape, ready for a tensor, by checkpoint name.
    pub fn data(&self, name: &str) -> Option<TensorData> {
        self.slot(name).map(|slot| self.slot_data(slot))
    }

    /// A slot's values with its shape.
    fn slot_data(&self, slot: &ParamSlot) -> TensorData {
        TensorData::new(self.values[slot.range()].to_vec(), slot.shape.clone())
    }

    /// Mutable values of a parameter by checkpoint name.
    pub fn get_mut(&mut self, name: &str) -> Option<&mut [f32]> {
        let r = self.slot(name)?.range();
        Some(&mut self.values[r])
    }

    /// Writes these values into `module` (same structure) as tensors on `device`; on an
    /// autodiff device they require gradients.
    pub fn load_into<M: Module>(&self, module: M, device: &Device) -> M {
        struct Load<'a> {
            store: &'a ParamStore,
            next: usize,
            device: &'a Device,
        }
        impl ModuleMapper for Load<'_> {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let Some(slot) = self.store.slots.get(self.next) else {
                    return param;
                };
                self.next += 1;
                let t = Tensor::<D>::from_data(self.store.slot_data(slot), self.device);
                let t = if self.device.is_autodiff() {
                    t.require_grad()
                } else {
                    t
                };
                let (id, _, mapper) = param.consume();
                Param::from_mapped_value(id, t, mapper)
            }
        }
        module.map(&mut Load {
            store: self,
            next: 0,
            device,
        })
    }
}

/// Concatenates 1-D tensors and reads them in one transfer (one read per tensor costs ~20 µs).
fn flatten(parts: Vec<Tensor<1>>) -> Vec<f32> {
    if parts.is_empty() {
        return Vec::new();
    }
    Tensor::cat(parts, 0)
        .into_data()
        .try_into_vec::<f32>()
        .expect("parameters are f32 tensors")
}
