//! The BEV detector on the engine's kernels: train-bev's DETR (its weights
//! taken from the burn model) run on one frame without a tensor library.
//!
//! - Layout: one image, NHWC ([h, w, c], channels innermost), so every
//!   convolution is an im2col patch matrix [pixels, k*k*c_in] times the
//!   weight held k-major [k*k*c_in, c_out], the engine's broadcast kernel
//!   (runtime-dispatched AVX-512 / AVX2 + FMA / portable), built a band of
//!   output rows at a time so the product reads it from cache.
//! - BatchNorm (inference statistics) is folded into the convolution before
//!   it: w' = w s, b' = beta - mean s with s = gamma / sqrt(var + eps).
//! - The transformer as `train_bev::transformer` (post-norm, positions added
//!   to queries and keys at every layer), and only the last decoder layer's
//!   heads: the auxiliary heads matter in training only.
//!
//! Outputs match burn's forward to float rounding (unit test below); the
//! detections come from the same manifest rules (threshold, top-k,
//! `decode_attrs`). `bevpilot bench bev` times both.

use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, LayerNorm, Linear, PaddingConfig2d};
use burn::tensor::Tensor;
use image::RgbImage;
use train_bev::backbone::BasicBlock;
use train_bev::model::{BevDetr, QueryKind};
use train_bev::transformer::{DecoderLayer, EncoderLayer, FeedForward};
use train_bev::{Detect, Detection, Detector, DetectorManifest};

use crate::engine::kernels::{matmul_kmajor, softmax, Isa};
use crate::error::{Error, Result};

/// LayerNorm's epsilon: `LayerNormConfig`'s default, which the detector's
/// layers are built with (burn keeps the field private).
const LN_EPS: f32 = 1e-5;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32 weights")
}

fn unsupported(what: String) -> Error {
    Error::Invalid(format!("the detector engine: {what}"))
}

/// Values of a convolution's patch matrix built at a time [f32]: 256 KiB,
/// a band of output rows that stays in a core's L2 cache for the product.
const BAND_FLOATS: usize = 64 * 1024;

/// A convolution with the BatchNorm after it folded in.
struct Conv {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    /// [k * k * cin, cout], rows in patch order (ky, kx, ci).
    wt: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv {
    fn new(conv: &Conv2d, bn: Option<&BatchNorm>) -> Result<Self> {
        let [cout, cin, kh, kw] = conv.weight.val().dims();
        if kh != kw || conv.groups != 1 || conv.dilation != [1, 1] || conv.stride[0] != conv.stride[1] {
            return Err(unsupported(format!(
                "a {kh}x{kw} convolution with stride {:?}, dilation {:?}, {} groups (square, undilated, ungrouped only)",
                conv.stride, conv.dilation, conv.groups
            )));
        }
        let pad = match conv.padding {
            PaddingConfig2d::Valid => 0,
            PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => t,
            ref p => {
                return Err(unsupported(format!(
                    "padding {p:?} (valid or equal explicit padding only)"
                )))
            }
        };
        let w = values(conv.weight.val());
        let mut bias = match &conv.bias {
            Some(b) => values(b.val()),
            None => vec![0.0; cout],
        };
        let mut scale = vec![1.0f32; cout];
        if let Some(bn) = bn {
            let (g, beta) = (values(bn.gamma.val()), values(bn.beta.val()));
            let (mean, var) = (values(bn.running_mean.value()), values(bn.running_var.value()));
            for c in 0..cout {
                scale[c] = g[c] / (var[c] + bn.epsilon as f32).sqrt();
                bias[c] = beta[c] + (bias[c] - mean[c]) * scale[c];
            }
        }
        let k = kh;
        let mut wt = vec![0.0f32; k * k * cin * cout];
        for co in 0..cout {
            for ci in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        wt[((ky * k + kx) * cin + ci) * cout + co] = w[((co * cin + ci) * k + ky) * k + kx] * scale[co];
                    }
                }
            }
        }
        Ok(Self {
            cin,
            cout,
            k,
            stride: conv.stride[0],
            pad,
            wt,
            bias,
        })
    }

    /// The patches of output rows `oys` (every output column) of x [h, w,
    /// cin] into `patches` [rows * ow, k * k * cin], each value written
    /// once: the k * cin values of one kernel row are contiguous in x
    /// unless the patch crosses the image's left or right edge.
    fn im2col(&self, x: &[f32], h: usize, w: usize, oys: std::ops::Range<usize>, ow: usize, patches: &mut [f32]) {
        let (k, cin) = (self.k, self.cin);
        let (kk, span) = (k * k * cin, k * cin);
        for (r, oy) in oys.enumerate() {
            for ox in 0..ow {
                let row = &mut patches[(r * ow + ox) * kk..][..kk];
                let ix0 = (ox * self.stride) as isize - self.pad as isize;
                for ky in 0..k {
                    let dst = &mut row[ky * span..][..span];
                    let iy = (oy * self.stride + ky) as isize - self.pad as isize;
                    if iy < 0 || iy >= h as isize {
                        dst.fill(0.0);
                    } else if ix0 >= 0 && ix0 as usize + k <= w {
                        let src = (iy as usize * w + ix0 as usize) * cin;
                        dst.copy_from_slice(&x[src..src + span]);
                    } else {
                        for kx in 0..k {
                            let ix = ix0 + kx as isize;
                            let d = &mut dst[kx * cin..][..cin];
                            if ix < 0 || ix >= w as isize {
                                d.fill(0.0);
                            } else {
                                let src = (iy as usize * w + ix as usize) * cin;
                                d.copy_from_slice(&x[src..src + cin]);
                            }
                        }
                    }
                }
            }
        }
    }

    fn out_size(&self, n: usize) -> usize {
        (n + 2 * self.pad - self.k) / self.stride + 1
    }

    /// x [h, w, cin] -> ([oh, ow, cout], oh, ow), bias added.
    fn forward(&self, isa: Isa, x: &[f32], h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        let (oh, ow) = (self.out_size(h), self.out_size(w));
        let (k, cin) = (self.k, self.cin);
        let mut y = vec![0.0f32; oh * ow * self.cout];
        if k == 1 && self.stride == 1 && self.pad == 0 {
            matmul_kmajor(isa, &self.wt, self.cout, cin, x, h * w, &mut y);
        } else {
            // The patch matrix [pixels, k * k * cin] a band of output rows
            // at a time, so it is read back from cache rather than memory.
            let kk = k * k * cin;
            let band = (BAND_FLOATS / (ow * kk)).clamp(1, oh);
            let mut patches = vec![0.0f32; band * ow * kk];
            for oy0 in (0..oh).step_by(band) {
                let rows = band.min(oh - oy0);
                let patches = &mut patches[..rows * ow * kk];
                self.im2col(x, h, w, oy0..oy0 + rows, ow, patches);
                let out = &mut y[oy0 * ow * self.cout..(oy0 + rows) * ow * self.cout];
                matmul_kmajor(isa, &self.wt, self.cout, kk, patches, rows * ow, out);
            }
        }
        for px in y.chunks_exact_mut(self.cout) {
            px.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
        }
        (y, oh, ow)
    }
}

fn relu_in_place(x: &mut [f32]) {
    x.iter_mut().for_each(|v| *v = v.max(0.0));
}

/// A ResNet BasicBlock: relu(bn2(conv2(relu(bn1(conv1 x)))) + shortcut).
struct Block {
    conv1: Conv,
    conv2: Conv,
    downsample: Option<Conv>,
}

impl Block {
    fn new(b: &BasicBlock) -> Result<Self> {
        Ok(Self {
            conv1: Conv::new(&b.conv1, Some(&b.bn1))?,
            conv2: Conv::new(&b.conv2, Some(&b.bn2))?,
            downsample: b
                .downsample
                .as_ref()
                .map(|d| Conv::new(&d.conv, Some(&d.bn)))
                .transpose()?,
        })
    }

    fn forward(&self, isa: Isa, x: Vec<f32>, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        let (mut y, oh, ow) = self.conv1.forward(isa, &x, h, w);
        relu_in_place(&mut y);
        let (mut y, oh, ow) = self.conv2.forward(isa, &y, oh, ow);
        let shortcut = match &self.downsample {
            Some(d) => d.forward(isa, &x, h, w).0,
            None => x,
        };
        y.iter_mut().zip(&shortcut).for_each(|(v, s)| *v = (*v + s).max(0.0));
        (y, oh, ow)
    }
}

/// 3x3 max pooling, stride 2, padding 1 (padding never wins), on [h, w, c].
fn maxpool3s2(x: &[f32], h: usize, w: usize, c: usize) -> (Vec<f32>, usize, usize) {
    let (oh, ow) = ((h + 2 - 3) / 2 + 1, (w + 2 - 3) / 2 + 1);
    let mut y = vec![f32::NEG_INFINITY; oh * ow * c];
    for oy in 0..oh {
        for ox in 0..ow {
            let out = &mut y[(oy * ow + ox) * c..][..c];
            for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                for ix in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w) {
                    let src = &x[(iy * w + ix) * c..][..c];
                    out.iter_mut().zip(src).for_each(|(o, s)| *o = o.max(*s));
                }
            }
        }
    }
    (y, oh, ow)
}

/// A linear layer: burn holds the weight [in, out], which is k-major.
struct Dense {
    n: usize,
    k: usize,
    wt: Vec<f32>,
    bias: Vec<f32>,
}

impl Dense {
    fn new(l: &Linear) -> Self {
        let [k, n] = l.weight.val().dims();
        Self {
            n,
            k,
            wt: values(l.weight.val()),
            bias: l.bias.as_ref().map(|b| values(b.val())).unwrap_or_else(|| vec![0.0; n]),
        }
    }

    /// x [m, k] -> [m, n]
    fn forward(&self, isa: Isa, x: &[f32]) -> Vec<f32> {
        let m = x.len() / self.k;
        let mut y = vec![0.0f32; m * self.n];
        matmul_kmajor(isa, &self.wt, self.n, self.k, x, m, &mut y);
        for row in y.chunks_exact_mut(self.n) {
            row.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
        }
        y
    }
}

struct Norm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Norm {
    fn new(n: &LayerNorm) -> Self {
        let gamma = values(n.gamma.val());
        let beta = n
            .beta
            .as_ref()
            .map(|b| values(b.val()))
            .unwrap_or_else(|| vec![0.0; gamma.len()]);
        Self { gamma, beta }
    }

    /// LayerNorm of every row of x [m, d] in place.
    fn apply(&self, x: &mut [f32]) {
        let d = self.gamma.len();
        for row in x.chunks_exact_mut(d) {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + LN_EPS).sqrt();
            for ((v, g), b) in row.iter_mut().zip(&self.gamma).zip(&self.beta) {
                *v = (*v - mean) * inv * g + b;
            }
        }
    }
}

fn add(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// `norm(x + y)` into x.
fn add_norm(x: &mut [f32], y: &[f32], norm: &Norm) {
    x.iter_mut().zip(y).for_each(|(a, b)| *a += b);
    norm.apply(x);
}

/// burn's MultiHeadAttention: softmax(Q K^T / sqrt(d_k)) V per head, then
/// the output projection.
struct Attention {
    query: Dense,
    key: Dense,
    value: Dense,
    output: Dense,
    heads: usize,
}

impl Attention {
    fn new(a: &burn::nn::attention::MultiHeadAttention) -> Result<Self> {
        if a.quiet_softmax {
            return Err(unsupported("attention with quiet softmax".into()));
        }
        Ok(Self {
            query: Dense::new(&a.query),
            key: Dense::new(&a.key),
            value: Dense::new(&a.value),
            output: Dense::new(&a.output),
            heads: a.n_heads,
        })
    }

    /// q_in [nq, d], k_in and v_in [nk, d] -> [nq, d]
    fn forward(&self, isa: Isa, q_in: &[f32], k_in: &[f32], v_in: &[f32]) -> Vec<f32> {
        let d = self.query.n;
        let dk = d / self.heads;
        let (q, k, v) = (
            self.query.forward(isa, q_in),
            self.key.forward(isa, k_in),
            self.value.forward(isa, v_in),
        );
        let (nq, nk) = (q.len() / d, k.len() / d);
        let inv = 1.0 / (dk as f32).sqrt();
        let mut ctx = vec![0.0f32; nq * d];
        let (mut qh, mut kt, mut vh) = (vec![0.0f32; nq * dk], vec![0.0f32; dk * nk], vec![0.0f32; nk * dk]);
        let (mut scores, mut ch) = (vec![0.0f32; nq * nk], vec![0.0f32; nq * dk]);
        for h in 0..self.heads {
            for i in 0..nq {
                qh[i * dk..][..dk].copy_from_slice(&q[i * d + h * dk..][..dk]);
            }
            for j in 0..nk {
                vh[j * dk..][..dk].copy_from_slice(&v[j * d + h * dk..][..dk]);
                for c in 0..dk {
                    kt[c * nk + j] = k[j * d + h * dk + c];
                }
            }
            matmul_kmajor(isa, &kt, nk, dk, &qh, nq, &mut scores); // [nq, nk]
            for row in scores.chunks_exact_mut(nk) {
                row.iter_mut().for_each(|s| *s *= inv);
                softmax(isa, row);
            }
            matmul_kmajor(isa, &vh, dk, nk, &scores, nq, &mut ch); // [nq, dk]
            for i in 0..nq {
                ctx[i * d + h * dk..][..dk].copy_from_slice(&ch[i * dk..][..dk]);
            }
        }
        self.output.forward(isa, &ctx)
    }
}

struct Ffn {
    linear1: Dense,
    linear2: Dense,
}

impl Ffn {
    fn new(f: &FeedForward) -> Self {
        Self {
            linear1: Dense::new(&f.linear1),
            linear2: Dense::new(&f.linear2),
        }
    }

    fn forward(&self, isa: Isa, x: &[f32]) -> Vec<f32> {
        let mut h = self.linear1.forward(isa, x);
        relu_in_place(&mut h);
        self.linear2.forward(isa, &h)
    }
}

struct Encoder {
    attn: Attention,
    norm1: Norm,
    ffn: Ffn,
    norm2: Norm,
}

impl Encoder {
    fn new(l: &EncoderLayer) -> Result<Self> {
        Ok(Self {
            attn: Attention::new(&l.self_attn)?,
            norm1: Norm::new(&l.norm1),
            ffn: Ffn::new(&l.ffn),
            norm2: Norm::new(&l.norm2),
        })
    }

    /// x [n, d], pos [n, d]
    fn forward(&self, isa: Isa, x: &mut [f32], pos: &[f32]) {
        let q = add(x, pos);
        let a = self.attn.forward(isa, &q, &q, x);
        add_norm(x, &a, &self.norm1);
        let f = self.ffn.forward(isa, x);
        add_norm(x, &f, &self.norm2);
    }
}

struct Decoder {
    self_attn: Attention,
    norm1: Norm,
    cross_attn: Attention,
    norm2: Norm,
    ffn: Ffn,
    norm3: Norm,
}

impl Decoder {
    fn new(l: &DecoderLayer) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::new(&l.self_attn)?,
            norm1: Norm::new(&l.norm1),
            cross_attn: Attention::new(&l.cross_attn)?,
            norm2: Norm::new(&l.norm2),
            ffn: Ffn::new(&l.ffn),
            norm3: Norm::new(&l.norm3),
        })
    }

    /// tgt [q, d], query_pos [q, d], memory and memory + pos [n, d]
    fn forward(&self, isa: Isa, tgt: &mut [f32], query_pos: &[f32], memory: &[f32], memory_pos: &[f32]) {
        let q = add(tgt, query_pos);
        let a = self.self_attn.forward(isa, &q, &q, tgt);
        add_norm(tgt, &a, &self.norm1);
        let a = self.cross_attn.forward(isa, &add(tgt, query_pos), memory_pos, memory);
        add_norm(tgt, &a, &self.norm2);
        let f = self.ffn.forward(isa, tgt);
        add_norm(tgt, &f, &self.norm3);
    }
}

/// The detector, ready to run on the engine's kernels.
pub struct DetectorEngine {
    pub manifest: DetectorManifest,
    isa: Isa,
    stem: Conv,
    blocks: Vec<Block>,
    input_proj: Conv,
    /// [n, d]
    pos: Vec<f32>,
    /// Learned query embeddings [q, d] (learned queries only).
    queries: Option<Vec<f32>>,
    encoder: Vec<Encoder>,
    decoder: Vec<Decoder>,
    class: Ffn,
    attr: Ffn,
    /// Each query's attribute starting point [q, A] and the raw outputs' scale [A].
    attr_base: Vec<f32>,
    attr_scale: Vec<f32>,
}

impl DetectorEngine {
    /// The engine for a loaded detector, on the best instruction set here.
    pub fn new(det: &Detector) -> Result<Self> {
        Self::with_isa(det, Isa::detect())
    }

    pub fn with_isa(det: &Detector, isa: Isa) -> Result<Self> {
        let m: &BevDetr = &det.model;
        let cfg = &det.manifest.model;
        let pool = &m.backbone.maxpool;
        if pool.kernel_size != [3, 3] || pool.stride != [2, 2] || pool.dilation != [1, 1] || pool.ceil_mode {
            return Err(unsupported(format!(
                "max pooling {:?} / stride {:?} (3x3, stride 2 only)",
                pool.kernel_size, pool.stride
            )));
        }
        let blocks = m
            .backbone
            .layers
            .iter()
            .flat_map(|s| &s.blocks)
            .map(Block::new)
            .collect::<Result<_>>()?;
        Ok(Self {
            manifest: det.manifest.clone(),
            isa,
            stem: Conv::new(&m.backbone.conv1, Some(&m.backbone.bn1))?,
            blocks,
            input_proj: Conv::new(&m.input_proj, None)?,
            pos: values(m.pos_embed.val()),
            queries: m.query_embed.as_ref().map(|q| values(q.val())),
            encoder: m.encoder.iter().map(Encoder::new).collect::<Result<_>>()?,
            decoder: m.decoder.iter().map(Decoder::new).collect::<Result<_>>()?,
            class: Ffn {
                linear1: Dense::new(&m.class_head.linear1),
                linear2: Dense::new(&m.class_head.linear2),
            },
            attr: Ffn {
                linear1: Dense::new(&m.attr_head.linear1),
                linear2: Dense::new(&m.attr_head.linear2),
            },
            attr_base: cfg.attr_base().try_to_vec::<f32>().expect("f32"),
            attr_scale: cfg.attr_scale(),
        })
    }

    /// The image as the model's input, [h, w, 3] normalised.
    fn input(&self, img: &RgbImage) -> Result<Vec<f32>> {
        let m = &self.manifest;
        m.check_image(img)?;
        Ok(img
            .as_raw()
            .iter()
            .map(|&p| (p as f32 / 255.0 - m.pixel_mean) / m.pixel_std)
            .collect())
    }

    /// Existence probabilities [q] and normalised attributes [q * A], as
    /// `Detector::raw` gives them.
    pub fn raw(&self, img: &RgbImage) -> Result<(Vec<f32>, Vec<f32>)> {
        let isa = self.isa;
        let x = self.input(img)?;
        let (mut x, h, w) = self.stem.forward(isa, &x, img.height() as usize, img.width() as usize);
        relu_in_place(&mut x);
        let (mut x, mut h, mut w) = maxpool3s2(&x, h, w, self.stem.cout);
        for b in &self.blocks {
            (x, h, w) = b.forward(isa, x, h, w);
        }
        let (mut memory, _, _) = self.input_proj.forward(isa, &x, h, w); // [n, d]
        for layer in &self.encoder {
            layer.forward(isa, &mut memory, &self.pos);
        }
        let (mut tgt, query_pos) = match &self.queries {
            Some(q) => (vec![0.0f32; q.len()], q.as_slice()),
            None => (memory.clone(), self.pos.as_slice()),
        };
        let memory_pos = add(&memory, &self.pos);
        for layer in &self.decoder {
            layer.forward(isa, &mut tgt, query_pos, &memory, &memory_pos);
        }
        let probs: Vec<f32> = self.class.forward(isa, &tgt).iter().map(|&l| sigmoid(l)).collect();
        let a = self.attr_scale.len();
        let mut attrs = self.attr.forward(isa, &tgt);
        let learned = self.manifest.model.queries == QueryKind::Learned;
        for (row, base) in attrs.chunks_exact_mut(a).zip(self.attr_base.chunks_exact(a)) {
            for j in 0..a {
                row[j] = if learned && j < 2 {
                    sigmoid(row[j]) * self.attr_scale[j]
                } else {
                    base[j] + row[j] * self.attr_scale[j]
                };
            }
        }
        Ok((probs, attrs))
    }

    pub fn detect(&self, img: &RgbImage) -> Result<Vec<Detection>> {
        let (probs, attrs) = self.raw(img)?;
        Ok(self.manifest.detections(&probs, &attrs))
    }
}

/// Frames detect on the rayon pool, one frame a task (each frame's
/// arithmetic is the same whichever thread runs it).
impl Detect for DetectorEngine {
    fn detect_frames(&self, images: &[&RgbImage]) -> train_bev::Result<Vec<Vec<Detection>>> {
        use rayon::prelude::*;
        images.par_iter().map(|img| self.detect(img).map_err(as_bev)).collect()
    }
}

/// [`DetectorEngine::new`] for a loaded detector, boxed as the detector a
/// later stage runs over its frames.
pub fn engine_for(det: &Detector) -> train_bev::Result<Box<dyn Detect>> {
    Ok(Box::new(DetectorEngine::new(det).map_err(as_bev)?))
}

/// This crate's error as the detector crate's (its own errors pass through).
fn as_bev(e: Error) -> train_bev::Error {
    match e {
        Error::Bev(e) => e,
        Error::Core(e) => train_bev::Error::Core(e),
        Error::Data(e) => train_bev::Error::Dataset(e),
        e => train_bev::Error::Invalid(e.to_string()),
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Param, RunningState};
    use burn::tensor::{Device, Distribution};
    use train_bev::config::TrainConfig;

    /// A tiny detector whose BatchNorms hold non-trivial statistics, so the
    /// folding is exercised.
    fn detector(queries: QueryKind) -> Detector {
        let device = Device::flex();
        let view = dataset_gen::DatasetConfig::preset(bevpilot_core::Preset::Tiny)
            .camera
            .view();
        let mut cfg = TrainConfig::preset(bevpilot_core::Preset::Tiny, &view, 0).model;
        cfg.queries = queries;
        let mut model = cfg.init_seeded(&device, 7);
        let perturb = |bn: &mut BatchNorm| {
            let [c] = bn.gamma.val().dims();
            let r = |lo: f64, hi: f64| Tensor::<1>::random([c], Distribution::Uniform(lo, hi), &device);
            bn.gamma = Param::from_tensor(r(0.5, 1.5));
            bn.beta = Param::from_tensor(r(-0.3, 0.3));
            bn.running_mean = RunningState::new(r(-0.2, 0.2));
            bn.running_var = RunningState::new(r(0.5, 2.0));
        };
        perturb(&mut model.backbone.bn1);
        for block in model.backbone.layers.iter_mut().flat_map(|s| s.blocks.iter_mut()) {
            perturb(&mut block.bn1);
            perturb(&mut block.bn2);
            if let Some(d) = &mut block.downsample {
                perturb(&mut d.bn);
            }
        }
        Detector::new(model, cfg, 0.0, 1000, device)
    }

    fn image(w: usize, h: usize) -> RgbImage {
        RgbImage::from_fn(w as u32, h as u32, |x, y| {
            image::Rgb([(x * 7 + y * 3) as u8, (x * y) as u8, (200 - (x + 2 * y) % 200) as u8])
        })
    }

    #[test]
    fn matches_burns_forward_on_every_instruction_set() {
        for queries in [QueryKind::Anchor, QueryKind::Learned] {
            let det = detector(queries);
            let m = &det.manifest.model;
            let img = image(m.image_w, m.image_h);
            let (p_ref, a_ref) = det.raw(&[&img]).unwrap().pop().unwrap();
            for isa in Isa::available() {
                let eng = DetectorEngine::with_isa(&det, isa).unwrap();
                let (p, a) = eng.raw(&img).unwrap();
                assert_eq!((p.len(), a.len()), (p_ref.len(), a_ref.len()));
                let worst = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(u, v)| (u - v).abs()).fold(0.0f32, f32::max);
                assert!(
                    worst(&p, &p_ref) < 1e-4,
                    "{queries:?} {isa:?} probabilities {}",
                    worst(&p, &p_ref)
                );
                assert!(
                    worst(&a, &a_ref) < 1e-4,
                    "{queries:?} {isa:?} attributes {}",
                    worst(&a, &a_ref)
                );
                let (d, d_ref) = (eng.detect(&img).unwrap(), det.detect(&img).unwrap());
                assert_eq!(d.len(), d_ref.len());
            }
        }
    }

    /// A convolution over more output rows than one band holds, with
    /// stride 1 and 2, against burn's: the bands, the last partial one and
    /// the patches crossing every edge.
    #[test]
    fn banded_convolutions_match_burns() {
        let device = Device::flex();
        let (cin, cout, h, w) = (16, 24, 61, 70);
        for stride in [1, 2] {
            let conv = burn::nn::conv::Conv2dConfig::new([cin, cout], [3, 3])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(&device);
            let x = Tensor::<4>::random([1, cin, h, w], Distribution::Uniform(-1.0, 1.0), &device);
            let want = values(conv.forward(x.clone()).permute([0, 2, 3, 1])); // [1, oh, ow, cout]
            let nhwc = values(x.permute([0, 2, 3, 1]));
            let c = Conv::new(&conv, None).unwrap();
            let (ow, kk) = (c.out_size(w), 9 * cin);
            assert!(BAND_FLOATS / (ow * kk) < c.out_size(h), "one band would hold every row");
            for isa in Isa::available() {
                let (y, oh, ow2) = c.forward(isa, &nhwc, h, w);
                assert_eq!((oh, ow2), (c.out_size(h), ow));
                let worst = y.iter().zip(&want).map(|(u, v)| (u - v).abs()).fold(0.0f32, f32::max);
                assert!(worst < 1e-4, "stride {stride} {isa:?}: off by {worst}");
            }
        }
    }

    /// A batch through the `Detect` trait, as sft-lora's data stage runs
    /// it: burn's detections frame by frame and in order (the threshold at
    /// 0 keeps every query, so the frames differ), and a wrong-sized frame's
    /// error names its size.
    #[test]
    fn the_engine_detects_a_batch_as_burn_does() {
        let det = detector(QueryKind::Anchor);
        let m = &det.manifest.model;
        let frames: Vec<RgbImage> = (0..5)
            .map(|k| {
                let mut img = image(m.image_w, m.image_h);
                img.pixels_mut().for_each(|p| p.0[0] = p.0[0].wrapping_add(40 * k));
                img
            })
            .collect();
        let refs: Vec<&RgbImage> = frames.iter().collect();
        let eng = engine_for(&det).unwrap();
        // Sorted by position: two scores within rounding may swap places.
        let sorted = |frames: Vec<Vec<Detection>>| -> Vec<Vec<Detection>> {
            frames
                .into_iter()
                .map(|mut f| {
                    f.sort_by(|a, b| (a.x, a.y).partial_cmp(&(b.x, b.y)).unwrap());
                    f
                })
                .collect()
        };
        let got = sorted(eng.detect_frames(&refs).unwrap());
        let want = sorted(det.detect_frames(&refs).unwrap());
        assert_eq!(got.len(), 5);
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.len(), w.len());
            for (a, b) in g.iter().zip(w) {
                let worst = [a.x - b.x, a.y - b.y, a.w - b.w, a.l - b.l, a.score - b.score]
                    .iter()
                    .fold(0.0f64, |m, d| m.max(d.abs()));
                assert!(worst < 1e-3, "{a:?} against {b:?}");
            }
        }
        assert_ne!(got[0], got[1], "the frames give different detections");
        let small = image(10, 12);
        let err = eng.detect_frames(&[&frames[0], &small]).unwrap_err().to_string();
        assert!(err.contains("10x12"), "{err}");
    }

    #[test]
    fn a_frame_of_the_wrong_size_is_an_error() {
        let det = detector(QueryKind::Anchor);
        let eng = DetectorEngine::new(&det).unwrap();
        let err = eng.detect(&image(10, 12)).unwrap_err().to_string();
        assert!(err.contains("10x12"), "{err}");
    }
}
