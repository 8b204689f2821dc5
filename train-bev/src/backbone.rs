//! ResNet backbone (He et al. 2016) without its pooling and classification
//! head: BasicBlocks with BatchNorm, depth 18 or 34, a width multiplier for the
//! small presets and a chosen output stride (stages past it keep their
//! resolution instead of halving it).

use bevpilot_core::config::FieldError;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Initializer, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Backbone shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneConfig {
    /// ResNet depth: 18 (blocks 2-2-2-2) or 34 (3-4-6-3).
    pub depth: usize,
    /// Channel multiplier on ResNet's 64-128-256-512 (1.0 = the original).
    pub width: f64,
    /// Residual stages used, 1..=4; the last stage's channels are the output C.
    pub stages: usize,
    /// Output stride in pixels: 4, 8, 16 or 32 (the stem alone is 4).
    pub out_stride: usize,
    /// Stem convolution kernel: 7 as in ResNet, 3 for the small presets (4x cheaper).
    pub stem_kernel: usize,
}

impl BackboneConfig {
    pub fn blocks(&self) -> &'static [usize] {
        match self.depth {
            34 => &[3, 4, 6, 3],
            _ => &[2, 2, 2, 2],
        }
    }

    /// Channels of stage `i` (0-based).
    pub fn stage_channels(&self, i: usize) -> usize {
        (((64 << i) as f64 * self.width).round() as usize).max(4)
    }

    pub fn stem_channels(&self) -> usize {
        self.stage_channels(0)
    }

    /// Channels of the output feature map (C).
    pub fn out_channels(&self) -> usize {
        self.stage_channels(self.stages - 1)
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        let bad = |field: &str, message: String| Err(FieldError::new(field, message));
        if self.depth != 18 && self.depth != 34 {
            return bad("depth", format!("must be 18 or 34, got {}", self.depth));
        }
        if !(1..=4).contains(&self.stages) {
            return bad("stages", format!("must be in 1..=4, got {}", self.stages));
        }
        if !(self.width > 0.0 && self.width <= 4.0) {
            return bad("width", format!("must be in (0, 4], got {}", self.width));
        }
        if self.stem_kernel.is_multiple_of(2) || self.stem_kernel > 7 {
            return bad("stem_kernel", format!("must be 1, 3, 5 or 7, got {}", self.stem_kernel));
        }
        let max_stride = 4 << (self.stages - 1);
        if ![4, 8, 16, 32].contains(&self.out_stride) || self.out_stride > max_stride {
            return bad(
                "out_stride",
                format!(
                    "must be 4, 8, 16 or 32 and at most {max_stride} with {} stages, got {}",
                    self.stages, self.out_stride
                ),
            );
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> Backbone {
        let stem_c = self.stem_channels();
        let mut layers = Vec::new();
        let mut in_c = stem_c;
        let mut stride_now = 4;
        for (i, &n) in self.blocks().iter().take(self.stages).enumerate() {
            let out_c = self.stage_channels(i);
            let stride = if i > 0 && stride_now < self.out_stride { 2 } else { 1 };
            stride_now *= stride;
            let blocks = (0..n)
                .map(|b| {
                    let (cin, s) = if b == 0 { (in_c, stride) } else { (out_c, 1) };
                    BasicBlock::new(cin, out_c, s, device)
                })
                .collect();
            layers.push(Stage { blocks });
            in_c = out_c;
        }
        Backbone {
            conv1: conv(3, stem_c, self.stem_kernel, 2, device),
            bn1: BatchNormConfig::new(stem_c).init(device),
            maxpool: MaxPool2dConfig::new([3, 3])
                .with_strides([2, 2])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(),
            layers,
        }
    }
}

/// A k x k convolution without bias (BatchNorm follows), padding k/2.
fn conv(cin: usize, cout: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .with_initializer(Initializer::KaimingNormal {
            gain: std::f64::consts::SQRT_2,
            fan_out_only: true,
        })
        .init(device)
}

/// 1x1 projection on the shortcut when the shape changes.
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

/// conv3x3-BN-ReLU-conv3x3-BN plus the shortcut, then ReLU.
#[derive(Module, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl BasicBlock {
    fn new(cin: usize, cout: usize, stride: usize, device: &Device) -> Self {
        let downsample = (cin != cout || stride != 1).then(|| Downsample {
            conv: conv(cin, cout, 1, stride, device),
            bn: BatchNormConfig::new(cout).init(device),
        });
        Self {
            conv1: conv(cin, cout, 3, stride, device),
            bn1: BatchNormConfig::new(cout).init(device),
            conv2: conv(cout, cout, 3, 1, device),
            bn2: BatchNormConfig::new(cout).init(device),
            downsample,
        }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = self.bn2.forward(self.conv2.forward(y));
        let shortcut = match &self.downsample {
            Some(d) => d.bn.forward(d.conv.forward(x)),
            None => x,
        };
        relu(y + shortcut)
    }
}

#[derive(Module, Debug)]
pub struct Stage {
    pub blocks: Vec<BasicBlock>,
}

#[derive(Module, Debug)]
pub struct Backbone {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub maxpool: MaxPool2d,
    pub layers: Vec<Stage>,
}

impl Backbone {
    /// [b, 3, H, W] -> [b, C, H / stride, W / stride]
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.bn1.forward(self.conv1.forward(x))); // [b, c0, H/2, W/2]
        let mut x = self.maxpool.forward(x); // [b, c0, H/4, W/4]
        for stage in &self.layers {
            for block in &stage.blocks {
                x = block.forward(x);
            }
        }
        x
    }
}
