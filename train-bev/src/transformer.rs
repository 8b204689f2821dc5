//! DETR's post-norm transformer layers: positional embeddings are added to
//! queries and keys at every layer (not once at the input), values stay
//! position-free. Dropout is left out: the CPU budget trains for few epochs.

use burn::module::Module;
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

fn attention(d: usize, heads: usize, device: &Device) -> MultiHeadAttention {
    MultiHeadAttentionConfig::new(d, heads).with_dropout(0.0).init(device)
}

/// Two-layer feed-forward block with ReLU.
#[derive(Module, Debug)]
pub struct FeedForward {
    pub linear1: Linear,
    pub linear2: Linear,
}

impl FeedForward {
    pub fn new(d: usize, d_ff: usize, device: &Device) -> Self {
        Self {
            linear1: LinearConfig::new(d, d_ff).init(device),
            linear2: LinearConfig::new(d_ff, d).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.linear2.forward(relu(self.linear1.forward(x)))
    }
}

#[derive(Module, Debug)]
pub struct EncoderLayer {
    pub self_attn: MultiHeadAttention,
    pub norm1: LayerNorm,
    pub ffn: FeedForward,
    pub norm2: LayerNorm,
}

impl EncoderLayer {
    pub fn new(d: usize, heads: usize, d_ff: usize, device: &Device) -> Self {
        Self {
            self_attn: attention(d, heads, device),
            norm1: LayerNormConfig::new(d).init(device),
            ffn: FeedForward::new(d, d_ff, device),
            norm2: LayerNormConfig::new(d).init(device),
        }
    }

    /// x: [b, n, d], pos: [1, n, d] -> [b, n, d]
    pub fn forward(&self, x: Tensor<3>, pos: Tensor<3>) -> Tensor<3> {
        let q = x.clone() + pos;
        let a = self.self_attn.forward(MhaInput::new(q.clone(), q, x.clone())).context;
        let x = self.norm1.forward(x + a);
        let f = self.ffn.forward(x.clone());
        self.norm2.forward(x + f)
    }
}

#[derive(Module, Debug)]
pub struct DecoderLayer {
    pub self_attn: MultiHeadAttention,
    pub norm1: LayerNorm,
    pub cross_attn: MultiHeadAttention,
    pub norm2: LayerNorm,
    pub ffn: FeedForward,
    pub norm3: LayerNorm,
}

impl DecoderLayer {
    pub fn new(d: usize, heads: usize, d_ff: usize, device: &Device) -> Self {
        Self {
            self_attn: attention(d, heads, device),
            norm1: LayerNormConfig::new(d).init(device),
            cross_attn: attention(d, heads, device),
            norm2: LayerNormConfig::new(d).init(device),
            ffn: FeedForward::new(d, d_ff, device),
            norm3: LayerNormConfig::new(d).init(device),
        }
    }

    /// tgt: [b, q, d], query_pos: [1 or b, q, d], memory: [b, n, d], memory_pos: [1, n, d] -> [b, q, d]
    pub fn forward(&self, tgt: Tensor<3>, query_pos: Tensor<3>, memory: Tensor<3>, memory_pos: Tensor<3>) -> Tensor<3> {
        let q = tgt.clone() + query_pos.clone();
        let a = self.self_attn.forward(MhaInput::new(q.clone(), q, tgt.clone())).context;
        let tgt = self.norm1.forward(tgt + a);
        let a = self
            .cross_attn
            .forward(MhaInput::new(
                tgt.clone() + query_pos,
                memory.clone() + memory_pos,
                memory,
            ))
            .context;
        let tgt = self.norm2.forward(tgt + a);
        let f = self.ffn.forward(tgt.clone());
        self.norm3.forward(tgt + f)
    }
}
