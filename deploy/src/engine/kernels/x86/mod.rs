//! x86-64 forms of the kernels: AVX-512 (F + BW, VNNI for int8) and AVX2 +
//! FMA. Every function here needs its features; callers check `Isa` first.

/// Runs `$body` with the const `$r` set to `$rows` (1..=4), so the tile's
/// accumulators are fixed-size arrays the compiler keeps in registers.
macro_rules! with_rows {
    ($rows:expr, $r:ident => $body:expr) => {
        match $rows {
            1 => {
                const $r: usize = 1;
                $body
            }
            2 => {
                const $r: usize = 2;
                $body
            }
            3 => {
                const $r: usize = 3;
                $body
            }
            _ => {
                const $r: usize = 4;
                $body
            }
        }
    };
}

pub mod avx2;
pub mod avx512;
