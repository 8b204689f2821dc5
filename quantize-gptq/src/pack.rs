//! The GPTQ checkpoint layout (AutoGPTQ): codes packed into int32 words as
//! one little-endian bit stream, value k at bits `bits * k` upward (so 2, 4
//! and 8 bits never straddle words and 3 bits do, as AutoGPTQ's 3-bit packing).
//!   qweight int32 [in * bits / 32, out]: the stream runs down each output column
//!   qzeros  int32 [groups, out * bits / 32]: the stream runs along each group's row
//!   scales  f16   [groups, out]
//!   g_idx   int32 [in]
//! `checkpoint_format: "gptq"` stores zero - 1 (masked to `bits`; loaders add
//! 1 back), `"gptq_v2"` the zero itself.

use crate::error::{Error, Result};

/// Packs `values` (each below 2^bits) into 32-bit words, LSB first.
pub fn pack_stream(values: &[u32], bits: u32) -> Vec<u32> {
    let total = values.len() * bits as usize;
    let mut words = vec![0u32; total.div_ceil(32)];
    for (k, &v) in values.iter().enumerate() {
        let bit = k * bits as usize;
        let (w, off) = (bit / 32, bit % 32);
        words[w] |= v << off;
        if off + bits as usize > 32 {
            words[w + 1] |= v >> (32 - off);
        }
    }
    words
}

/// The first `n` values of a packed stream.
pub fn unpack_stream(words: &[u32], bits: u32, n: usize) -> Vec<u32> {
    let mask = ((1u64 << bits) - 1) as u32;
    (0..n)
        .map(|k| {
            let bit = k * bits as usize;
            let (w, off) = (bit / 32, bit % 32);
            let mut v = words[w] >> off;
            if off + bits as usize > 32 {
                v |= words[w + 1] << (32 - off);
            }
            v & mask
        })
        .collect()
}

fn check_multiple(n: usize, bits: u32, what: &str) -> Result<usize> {
    if !(n * bits as usize).is_multiple_of(32) {
        return Err(Error::Invalid(format!(
            "{what} {n} x {bits} bits is not a whole number of 32-bit words"
        )));
    }
    Ok(n * bits as usize / 32)
}

/// qweight [in * bits / 32, out] (row-major) from codes [out, in].
pub fn pack_qweight(codes: &[u32], out: usize, inp: usize, bits: u32) -> Result<Vec<i32>> {
    let words = check_multiple(inp, bits, "input width")?;
    let mut q = vec![0i32; words * out];
    for n in 0..out {
        for (w, v) in pack_stream(&codes[n * inp..(n + 1) * inp], bits)
            .into_iter()
            .enumerate()
        {
            q[w * out + n] = v as i32;
        }
    }
    Ok(q)
}

/// Codes [out, in] from qweight.
pub fn unpack_qweight(qweight: &[i32], out: usize, inp: usize, bits: u32) -> Result<Vec<u32>> {
    let words = check_multiple(inp, bits, "input width")?;
    let mut codes = vec![0u32; out * inp];
    for n in 0..out {
        let col: Vec<u32> = (0..words).map(|w| qweight[w * out + n] as u32).collect();
        codes[n * inp..(n + 1) * inp].copy_from_slice(&unpack_stream(&col, bits, inp));
    }
    Ok(codes)
}

/// qzeros [groups, out * bits / 32] from zero points [out, groups]; `v1`:
/// the "gptq" format's zero - 1.
pub fn pack_qzeros(zeros: &[u32], out: usize, groups: usize, bits: u32, v1: bool) -> Result<Vec<i32>> {
    let words = check_multiple(out, bits, "output width")?;
    let mask = ((1u64 << bits) - 1) as u32;
    let mut q = Vec::with_capacity(groups * words);
    for g in 0..groups {
        let row: Vec<u32> = (0..out)
            .map(|n| {
                let z = zeros[n * groups + g];
                if v1 {
                    z.wrapping_sub(1) & mask
                } else {
                    z
                }
            })
            .collect();
        q.extend(pack_stream(&row, bits).into_iter().map(|v| v as i32));
    }
    Ok(q)
}

/// Zero points [out, groups] from qzeros.
pub fn unpack_qzeros(qzeros: &[i32], out: usize, groups: usize, bits: u32, v1: bool) -> Result<Vec<u32>> {
    let words = check_multiple(out, bits, "output width")?;
    let mut z = vec![0u32; out * groups];
    for g in 0..groups {
        let row: Vec<u32> = qzeros[g * words..(g + 1) * words].iter().map(|&v| v as u32).collect();
        for (n, v) in unpack_stream(&row, bits, out).into_iter().enumerate() {
            z[n * groups + g] = if v1 { v + 1 } else { v };
        }
    }
    Ok(z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn pack_unpack_round_trips_for_2_3_4_8_bits() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for bits in [2u32, 3, 4, 8] {
            let (out, inp, groups) = (64, 96, 3);
            let max = 1u32 << bits;
            let codes: Vec<u32> = (0..out * inp).map(|_| rng.random_range(0..max)).collect();
            let q = pack_qweight(&codes, out, inp, bits).unwrap();
            assert_eq!(q.len(), inp * bits as usize / 32 * out);
            assert_eq!(unpack_qweight(&q, out, inp, bits).unwrap(), codes, "{bits} bits");
            // v2 keeps any zero; v1 keeps 1..=max (0 would wrap).
            let zeros: Vec<u32> = (0..out * groups).map(|_| rng.random_range(1..max)).collect();
            for v1 in [false, true] {
                let qz = pack_qzeros(&zeros, out, groups, bits, v1).unwrap();
                assert_eq!(unpack_qzeros(&qz, out, groups, bits, v1).unwrap(), zeros);
            }
        }
        assert!(pack_qweight(&[0; 10], 1, 10, 4).is_err());
    }

    #[test]
    fn four_bit_values_sit_lsb_first() {
        let w = pack_stream(&[1, 2, 3, 4, 5, 6, 7, 8], 4);
        assert_eq!(w, vec![0x8765_4321]);
    }
}
