//! The DETR-style BEV detector (study section 3.2): ResNet features, a 1x1
//! projection to d_model, learned positional embeddings, a transformer
//! encoder-decoder over object queries and two MLP heads, existence
//! p_k = sigmoid(f_obj(h_k)) and attributes a_k = (x, y, w, l) normalised to
//! the view.
//!
//! Queries come in two kinds. `learned` is plain DETR: n free embeddings that
//! predict absolute positions. `anchor` (the default) gives every feature cell
//! one query whose positional embedding is the cell's and whose content starts
//! as the encoder's output at that cell; it predicts an offset from the cell
//! centre (Anchor-DETR / DAB-DETR style), which converges many times faster.

use bevpilot_core::config::FieldError;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::backbone::{Backbone, BackboneConfig};
use crate::transformer::{DecoderLayer, EncoderLayer};

/// Object-query kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryKind {
    /// One query per feature cell, predicting an offset from the cell centre.
    Anchor,
    /// `num_queries` learned embeddings predicting absolute positions (plain DETR).
    Learned,
}

/// How attributes are normalised to the view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttrNorm {
    /// x and w by the view's width, y and l by its length: a 30 x 80 m view
    /// then weighs a metre along y 2.7 times less than across.
    PerAxis,
    /// Everything by the view's width, so a metre weighs the same on every axis.
    Isotropic,
}

/// Typical vehicle size used as the size heads' starting point [m].
pub const PRIOR_W: f64 = 1.9;
pub const PRIOR_L: f64 = 4.6;

/// Model shape. Image size and metric view come from the dataset's camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub backbone: BackboneConfig,
    /// Transformer width (study: 256).
    pub d_model: usize,
    pub heads: usize,
    pub enc_layers: usize,
    pub dec_layers: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    pub queries: QueryKind,
    /// Query count for `learned` queries (anchor queries: one per feature cell).
    pub num_queries: usize,
    /// Also predict the relative heading as (sin, cos).
    pub heading: bool,
    pub attr_norm: AttrNorm,
    /// Input image width and height [px].
    pub image_w: usize,
    pub image_h: usize,
    /// Half extents of the view [m] (x right, y forward), to turn normalised
    /// attributes into metres.
    pub half_x_m: f64,
    pub half_y_m: f64,
    /// y of the view's centre in the ego frame [m] (the camera's forward offset).
    #[serde(default)]
    pub center_y_m: f64,
}

impl ModelConfig {
    pub fn grid(&self) -> (usize, usize) {
        let s = self.backbone.out_stride;
        (self.image_w.div_ceil(s), self.image_h.div_ceil(s))
    }

    /// Metres per normalised unit along x (w) and y (l).
    /// y of the view's far (top) edge in the ego frame [m].
    pub fn top_y_m(&self) -> f64 {
        self.center_y_m + self.half_y_m
    }

    pub fn norm_scale(&self) -> (f64, f64) {
        let (wx, wy) = (2.0 * self.half_x_m, 2.0 * self.half_y_m);
        match self.attr_norm {
            AttrNorm::PerAxis => (wx, wy),
            AttrNorm::Isotropic => (wx, wx),
        }
    }

    /// The view's extent in normalised units along x and y.
    pub fn norm_extent(&self) -> (f64, f64) {
        let (sx, sy) = self.norm_scale();
        (2.0 * self.half_x_m / sx, 2.0 * self.half_y_m / sy)
    }

    pub fn query_count(&self) -> usize {
        match self.queries {
            QueryKind::Anchor => {
                let (gw, gh) = self.grid();
                gw * gh
            }
            QueryKind::Learned => self.num_queries,
        }
    }

    /// Attribute vector length: x, y, w, l (+ sin, cos of the heading).
    pub fn attr_dim(&self) -> usize {
        if self.heading {
            6
        } else {
            4
        }
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        self.backbone.validate().map_err(|e| e.within("backbone"))?;
        if self.d_model == 0 || self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(FieldError::new(
                "d_model",
                format!(
                    "({}) must be a positive multiple of heads ({})",
                    self.d_model, self.heads
                ),
            ));
        }
        if self.dec_layers == 0 {
            return Err(FieldError::new("dec_layers", "must be at least 1"));
        }
        if self.queries == QueryKind::Learned && self.num_queries == 0 {
            return Err(FieldError::new("num_queries", "must be at least 1 for learned queries"));
        }
        let s = self.backbone.out_stride;
        if !self.image_w.is_multiple_of(s) || !self.image_h.is_multiple_of(s) {
            return Err(FieldError::new(
                "image_w",
                format!(
                    "image {}x{} must be a multiple of backbone.out_stride {s}",
                    self.image_w, self.image_h
                ),
            ));
        }
        Ok(())
    }

    /// A model initialised from `seed` (see [`bevpilot_core::train::seeded`]).
    pub fn init_seeded(&self, device: &Device, seed: u64) -> BevDetr {
        bevpilot_core::train::seeded(device, seed, || self.init(device))
    }

    pub fn init(&self, device: &Device) -> BevDetr {
        let (gw, gh) = self.grid();
        let d = self.d_model;
        let embed = |n: usize| Initializer::Normal { mean: 0.0, std: 1.0 }.init([n, d], device);
        let mlp = |out: usize| Mlp {
            linear1: LinearConfig::new(d, d).init(device),
            linear2: LinearConfig::new(d, out).init(device),
        };
        BevDetr {
            backbone: self.backbone.init(device),
            input_proj: Conv2dConfig::new([self.backbone.out_channels(), d], [1, 1]).init(device),
            pos_embed: embed(gw * gh),
            query_embed: (self.queries == QueryKind::Learned).then(|| embed(self.num_queries)),
            encoder: (0..self.enc_layers)
                .map(|_| EncoderLayer::new(d, self.heads, self.d_ff, device))
                .collect(),
            decoder: (0..self.dec_layers)
                .map(|_| DecoderLayer::new(d, self.heads, self.d_ff, device))
                .collect(),
            class_head: mlp(1),
            attr_head: mlp(self.attr_dim()),
        }
    }

    /// Starting point of each query's attributes [q, A]: the cell centre (anchor)
    /// or the view centre (learned) and the prior size, in normalised units.
    pub fn attr_base(&self) -> TensorData {
        let (gw, gh) = self.grid();
        let (sx, sy) = self.norm_scale();
        let (ex, ey) = self.norm_extent();
        let (w0, l0) = (PRIOR_W / sx, PRIOR_L / sy);
        let a = self.attr_dim();
        let mut v = Vec::with_capacity(self.query_count() * a);
        for k in 0..self.query_count() {
            let (x, y) = match self.queries {
                QueryKind::Anchor => (
                    ex * ((k % gw) as f64 + 0.5) / gw as f64,
                    ey * ((k / gw) as f64 + 0.5) / gh as f64,
                ),
                QueryKind::Learned => (0.5 * ex, 0.5 * ey),
            };
            v.extend([x, y, w0, l0].map(|f| f as f32));
            if self.heading {
                v.extend([0.0, 1.0]);
            }
        }
        TensorData::new(v, [self.query_count(), a])
    }

    /// Scale of the raw attribute outputs [A]: one feature cell (learned
    /// queries: the whole view, through a sigmoid, for positions).
    pub fn attr_scale(&self) -> Vec<f32> {
        let (gw, gh) = self.grid();
        let (ex, ey) = self.norm_extent();
        let (cx, cy) = ((ex / gw as f64) as f32, (ey / gh as f64) as f32);
        let (sx, sy) = match self.queries {
            QueryKind::Anchor => (cx, cy),
            QueryKind::Learned => (ex as f32, ey as f32),
        };
        let mut s = vec![sx, sy, cx, cy];
        if self.heading {
            s.extend([1.0, 1.0]);
        }
        s
    }
}

/// Linear-ReLU-Linear head.
#[derive(Module, Debug)]
pub struct Mlp {
    pub linear1: Linear,
    pub linear2: Linear,
}

impl Mlp {
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.linear2.forward(relu(self.linear1.forward(x)))
    }
}

/// Head outputs of one decoder layer.
#[derive(Debug, Clone)]
pub struct LayerOutput {
    /// Existence logits [b, q].
    pub logits: Tensor<2>,
    /// Normalised attributes [b, q, A].
    pub attrs: Tensor<3>,
}

#[derive(Module, Debug)]
pub struct BevDetr {
    pub backbone: Backbone,
    pub input_proj: Conv2d,
    /// Learned positional embedding of every feature cell [h*w, d].
    pub pos_embed: Param<Tensor<2>>,
    /// Learned query embeddings [n, d] (learned queries only).
    pub query_embed: Option<Param<Tensor<2>>>,
    pub encoder: Vec<EncoderLayer>,
    pub decoder: Vec<DecoderLayer>,
    pub class_head: Mlp,
    pub attr_head: Mlp,
}

impl BevDetr {
    /// Images [b, 3, H, W] (normalised) -> head outputs of every decoder layer,
    /// the last one last.
    pub fn forward(&self, images: Tensor<4>, cfg: &ModelConfig) -> Vec<LayerOutput> {
        let feat = self.input_proj.forward(self.backbone.forward(images)); // [b, d, h, w]
        let [b, d, h, w] = feat.dims();
        let mut memory = feat.reshape([b, d, h * w]).swap_dims(1, 2); // [b, n, d]
        let pos = self.pos_embed.val().unsqueeze::<3>(); // [1, n, d]
        for layer in &self.encoder {
            memory = layer.forward(memory, pos.clone());
        }
        let (mut tgt, query_pos) = match &self.query_embed {
            Some(q) => {
                let q = q.val().unsqueeze::<3>(); // [1, q, d]
                let [_, n, _] = q.dims();
                (Tensor::zeros([b, n, d], &memory.device()), q)
            }
            None => (memory.clone(), pos.clone()),
        };
        let base = Tensor::<2>::from_data(cfg.attr_base(), &memory.device()).unsqueeze::<3>(); // [1, q, A]
        let scale =
            Tensor::<1>::from_floats(cfg.attr_scale().as_slice(), &memory.device()).reshape([1, 1, cfg.attr_dim()]);
        let mut outputs = Vec::with_capacity(self.decoder.len());
        for layer in &self.decoder {
            tgt = layer.forward(tgt, query_pos.clone(), memory.clone(), pos.clone());
            let logits = self.class_head.forward(tgt.clone()).squeeze_dim::<2>(2); // [b, q]
            let raw = self.attr_head.forward(tgt.clone()); // [b, q, A]
            let attrs = match cfg.queries {
                QueryKind::Anchor => base.clone() + raw * scale.clone(),
                QueryKind::Learned => {
                    let xy =
                        burn::tensor::activation::sigmoid(raw.clone().narrow(2, 0, 2)) * scale.clone().narrow(2, 0, 2);
                    let rest = base.clone().narrow(2, 2, cfg.attr_dim() - 2)
                        + raw.narrow(2, 2, cfg.attr_dim() - 2) * scale.clone().narrow(2, 2, cfg.attr_dim() - 2);
                    Tensor::cat(vec![xy, rest], 2)
                }
            };
            outputs.push(LayerOutput { logits, attrs });
        }
        outputs
    }
}
