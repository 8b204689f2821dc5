//! Parity with the original GPTQ code on the shared one-layer fixture
//! (`tests/fixtures/layer.safetensors`): for each of its five configurations,
//! at least 99 % identical codes and an output error within 1 % of the
//! reference; round-to-nearest identical; the packed GPTQ tensors identical.

use std::path::{Path, PathBuf};

use bevpilot_core::gptq_format::{pack_qweight, pack_qzeros};
use bevpilot_core::tensors::Reader;
use quantize_gptq::gptq::GptqConfig;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/layer.safetensors")
}

fn configs() -> Vec<(&'static str, GptqConfig, bool)> {
    let g = GptqConfig::default();
    vec![
        ("asym_g128", g, false),
        ("asym_g128_actorder", GptqConfig { desc_act: true, ..g }, false),
        (
            "sym_g128_actorder_static",
            GptqConfig {
                sym: true,
                desc_act: true,
                static_groups: true,
                ..g
            },
            false,
        ),
        (
            "asym_perchannel_3bit",
            GptqConfig {
                bits: 3,
                group_size: -1,
                ..g
            },
            false,
        ),
        ("rtn_asym_g128", g, true),
    ]
}

#[test]
fn every_configuration_matches_the_reference() {
    let fx_bytes = std::fs::read(fixture()).unwrap();
    let fx_path = fixture();
    let fx = Reader::new(&fx_bytes, &fx_path).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    for (name, cfg, rtn) in configs() {
        let out = dir.join(format!("{name}.safetensors"));
        let report = quantize_gptq::layer::run(&fixture(), &out, &cfg, rtn, 64).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let got = Reader::new(&bytes, &out).unwrap();
        let (_, codes) = got.i32("codes", 2).unwrap();
        let (_, want) = fx.i32(&format!("{name}.codes"), 2).unwrap();
        let same = codes.iter().zip(&want).filter(|(a, b)| a == b).count() as f64 / want.len() as f64;
        let ref_err = fx.st.tensor(&format!("{name}.output_sq_error")).unwrap();
        let ref_err = f64::from_le_bytes(ref_err.data()[..8].try_into().unwrap());
        let rel = (report.output_sq_error - ref_err).abs() / ref_err;
        println!(
            "{name}: {:.2} % identical codes, error {:.1} vs {ref_err:.1} ({:+.3} %)",
            100.0 * same,
            report.output_sq_error,
            100.0 * (report.output_sq_error / ref_err - 1.0)
        );
        if rtn {
            assert_eq!(codes, want, "{name}: RTN codes differ");
        } else {
            assert!(same >= 0.99, "{name}: only {:.2} % identical codes", 100.0 * same);
        }
        assert!(
            rel < 0.01,
            "{name}: error {} vs reference {ref_err}",
            report.output_sq_error
        );
        let (_, g_idx) = got.i32("g_idx", 1).unwrap();
        let (_, want_g) = fx.i32(&format!("{name}.g_idx"), 1).unwrap();
        assert_eq!(g_idx, want_g, "{name}: g_idx");
        if !report.output_sq_error.is_finite() || report.output_sq_error >= report.rtn_sq_error && !rtn {
            panic!(
                "{name}: GPTQ {} not better than RTN {}",
                report.output_sq_error, report.rtn_sq_error
            );
        }
    }
}

#[test]
fn packing_the_reference_codes_gives_the_reference_tensors() {
    let bytes = std::fs::read(fixture()).unwrap();
    let path = fixture();
    let fx = Reader::new(&bytes, &path).unwrap();
    for (name, _, _) in configs().into_iter().filter(|(n, _, _)| !n.contains("3bit")) {
        let (s, codes) = fx.i32(&format!("{name}.codes"), 2).unwrap();
        let (out, inp) = (s[0], s[1]);
        let codes: Vec<u32> = codes.iter().map(|&c| c as u32).collect();
        let (_, qweight) = fx.i32(&format!("{name}.packed.qweight"), 2).unwrap();
        assert_eq!(pack_qweight(&codes, out, inp, 4).unwrap(), qweight, "{name}: qweight");
        let (zs, zero) = fx.f32(&format!("{name}.zero"), 2).unwrap();
        let zero: Vec<u32> = zero.iter().map(|&z| z as u32).collect();
        let (_, qzeros) = fx.i32(&format!("{name}.packed.qzeros"), 2).unwrap();
        assert_eq!(
            pack_qzeros(&zero, out, zs[1], 4, true).unwrap(),
            qzeros,
            "{name}: qzeros"
        );
    }
}
