//! The converter on the official-format fixtures, and its error cases.

mod common;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_radet::weights;
use radet_convert::{convert, ConvertError, ConvertOptions};

fn tiny(name: &str) -> PathBuf {
    common::fixtures().join("radet-tiny").join(name)
}

fn convert_to(dir: &Path, input: &str, out: &str, opts: &ConvertOptions) -> PathBuf {
    let o = dir.join(out);
    let s = convert(&tiny(input), &o, opts).unwrap();
    assert_eq!(s.output, o);
    o
}

fn load(p: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

#[test]
fn converts_all_three_fixtures_with_identical_tensors() {
    let dir = common::tmpdir("convert-three");
    let o = ConvertOptions::default();
    let zip = convert_to(&dir, "checkpoint.pth", "zip.safetensors", &o);
    let legacy = convert_to(&dir, "checkpoint-legacy.pth", "legacy.safetensors", &o);
    let fp16 = convert_to(&dir, "checkpoint-bare-fp16.pth", "fp16.safetensors", &o);

    let (a, b, c) = (load(&zip), load(&legacy), load(&fp16));
    assert_eq!(a.len(), 316);
    let cfg = weights::read_config(&zip).unwrap();
    let expected = weights::expected_tensors(&cfg).unwrap();
    assert_eq!(expected.len(), a.len());
    let mut rounded_differs = 0;
    for (name, shape) in &expected {
        let (ta, tb, tc) = (&a[name], &b[name], &c[name]);
        assert_eq!(ta.dims(), shape.as_slice(), "{name}");
        assert_eq!(ta.dtype(), DType::F32);
        assert_eq!(tb.dims(), ta.dims(), "{name}");
        assert_eq!(tc.dims(), ta.dims(), "{name}");
        let (va, vb, vc) = (common::f32s(ta), common::f32s(tb), common::f32s(tc));
        let vr = common::f32s(&ta.to_dtype(DType::F16).unwrap());
        // zip and legacy: bit-identical.
        assert!(
            va.iter().zip(&vb).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name}: zip and legacy differ"
        );
        // bare fp16: the fp32 values rounded to fp16.
        for ((x, y), &r) in va.iter().zip(&vc).zip(&vr) {
            assert_eq!(r.to_bits(), y.to_bits(), "{name}: {x} -> {y}, expected {r}");
            rounded_differs += (r != *x) as usize;
        }
    }
    assert!(rounded_differs > 0, "fp16 fixture should differ from fp32");
}

#[test]
fn inferred_config_and_metadata_roundtrip() {
    let dir = common::tmpdir("convert-meta");
    let out = dir.join("zip.safetensors");
    let s = convert(&tiny("checkpoint.pth"), &out, &ConvertOptions::default()).unwrap();
    let cfg = &s.config;
    assert_eq!(cfg.backbone.depth, 50);
    assert_eq!(cfg.backbone.base_channels, 16);
    assert_eq!(cfg.neck.in_channels, vec![128, 256, 512]);
    assert_eq!(cfg.neck.out_channels, 64);
    assert_eq!(cfg.head.feat_channels, 64);
    assert_eq!(cfg.head.stacked_convs, 4);
    assert_eq!(cfg.head.num_classes, 3);
    assert_eq!(cfg.classes, vec!["object_1", "object_2", "object_3"]);
    // The checkpoint's test_cfg / test pipeline are the official defaults.
    assert_eq!(cfg.test, candle_radet::TestConfig::default());
    assert_eq!(cfg.head.gn_groups, 32);
    assert_eq!(s.tensors, 316);
    assert_eq!(s.dropped, 53);
    assert!(s.mmcv);
    let line = s.to_string();
    assert!(
        line.contains("316 tensors") && line.contains("ResNet-50"),
        "{line}"
    );

    assert_eq!(&weights::read_config(&out).unwrap(), cfg);
    assert_eq!(&weights::check(&out).unwrap(), cfg);
    let h = weights::read_header(&out).unwrap();
    let m = &h.metadata;
    assert!(m[weights::SOURCE_CONFIG_KEY].contains("type='RADetHead'"));
    assert_eq!(m["radet.source.mmdet_version"], "2.11.0");
    assert_eq!(m["radet.source.mmcv_version"], "1.3.18");
    assert_eq!(m["radet.source.iter"], "100000");
    assert_eq!(m["radet.source.epoch"], "1");
    assert_eq!(m[weights::SOURCE_FORMAT_KEY], "zip");
    assert_eq!(
        m[candle_radet::config::FORMAT_KEY],
        candle_radet::config::FORMAT_VERSION
    );
}

#[test]
fn class_sources_and_half() {
    let dir = common::tmpdir("convert-classes");
    // A bare state dict has no classes: default names, then --dataset, then --classes.
    let bare = tiny("checkpoint-bare-fp16.pth");
    let s = convert(
        &bare,
        &dir.join("a.safetensors"),
        &ConvertOptions::default(),
    )
    .unwrap();
    assert_eq!(s.config.classes, vec!["class_0", "class_1", "class_2"]);
    assert!(!s.mmcv);
    let o = ConvertOptions {
        dataset: Some("tudl".into()),
        half: true,
        ..Default::default()
    };
    let out = dir.join("b.safetensors");
    let s = convert(&bare, &out, &o).unwrap();
    assert_eq!(s.config.classes, vec!["dragon", "frog", "can"]);
    assert_eq!(s.config.category_ids, Some(vec![1, 2, 3]));
    assert_eq!(s.config.dataset.as_deref(), Some("tudl"));
    let h = weights::read_header(&out).unwrap();
    assert!(h.tensors.iter().all(|t| t.dtype == weights::Dtype::F16));
    weights::check(&out).unwrap();
    // The dataset's class count must match the head (lmo has 8).
    let o = ConvertOptions {
        dataset: Some("lmo".into()),
        ..Default::default()
    };
    let out = dir.join("c.safetensors");
    let e = convert(&bare, &out, &o).unwrap_err();
    assert!(matches!(e, ConvertError::Classes { .. }), "{e}");
    assert!(e.to_string().contains("8 classes"), "{e}");
    assert!(!out.exists());
    let o = ConvertOptions {
        classes: Some(vec!["x".into(), "y".into(), "z".into()]),
        ..Default::default()
    };
    let s = convert(&tiny("checkpoint.pth"), &out, &o).unwrap();
    assert_eq!(s.config.classes, vec!["x", "y", "z"]);
}

#[test]
fn refuses_existing_output_and_input() {
    let dir = common::tmpdir("convert-overwrite");
    let out = dir.join("o.safetensors");
    std::fs::write(&out, b"keep me").unwrap();
    let e = convert(&tiny("checkpoint.pth"), &out, &ConvertOptions::default()).unwrap_err();
    assert!(matches!(e, ConvertError::OutputExists { .. }), "{e}");
    assert_eq!(std::fs::read(&out).unwrap(), b"keep me");
    let force = ConvertOptions {
        force: true,
        ..Default::default()
    };
    convert(&tiny("checkpoint.pth"), &out, &force).unwrap();
    weights::check(&out).unwrap();
    // The input itself, even with --force and through another path.
    let input = dir.join("in.pth");
    std::fs::copy(tiny("checkpoint.pth"), &input).unwrap();
    let before = std::fs::read(&input).unwrap();
    let other = dir.join(".").join("in.pth");
    let e = convert(&input, &other, &force).unwrap_err();
    assert!(matches!(e, ConvertError::SameAsInput { .. }), "{e}");
    assert_eq!(std::fs::read(&input).unwrap(), before);
}

fn assert_no_output(dir: &Path, out: &Path) {
    assert!(!out.exists(), "{} was written", out.display());
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
}

#[test]
fn bad_checkpoints_give_clear_errors_and_no_output() {
    let dir = common::tmpdir("convert-bad");
    let out = dir.join("o.safetensors");
    let o = ConvertOptions::default();

    let text = dir.join("notes.pth");
    std::fs::write(&text, "this is not a checkpoint\n").unwrap();
    let e = convert(&text, &out, &o).unwrap_err();
    assert!(matches!(e, ConvertError::NotACheckpoint { .. }), "{e}");
    assert_no_output(&dir, &out);

    for (name, cut) in [
        ("checkpoint.pth", 2),
        ("checkpoint-legacy.pth", 2),
        ("checkpoint-legacy.pth", 500),
    ] {
        let full = std::fs::read(tiny(name)).unwrap();
        let part = dir.join("cut.pth");
        std::fs::write(&part, &full[..full.len() / cut]).unwrap();
        let e = convert(&part, &out, &o).unwrap_err();
        assert!(
            matches!(e, ConvertError::Truncated { .. }),
            "{name}/{cut}: {e}"
        );
        assert_no_output(&dir, &out);
    }

    let missing = dir.join("nope.pth");
    let e = convert(&missing, &out, &o).unwrap_err();
    assert!(matches!(e, ConvertError::Io { .. }), "{e}");
    assert!(e.to_string().contains("nope.pth"), "{e}");
}

/// A safetensors file with one tensor and the given metadata.
fn write_safetensors(path: &Path, metadata: &str) {
    let header = format!(
        r#"{{"__metadata__":{metadata},"x":{{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}}}"#
    );
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(&1f32.to_le_bytes());
    std::fs::write(path, b).unwrap();
}

#[test]
fn safetensors_without_our_metadata() {
    let dir = common::tmpdir("convert-nometa");
    let p = dir.join("plain.safetensors");
    write_safetensors(&p, r#"{"format":"pt"}"#);
    let e = weights::read_config(&p).unwrap_err();
    assert!(matches!(e, candle_radet::Error::Metadata { .. }), "{e}");
    assert!(e.to_string().contains("radet.config"), "{e}");
    write_safetensors(&p, r#"{"radet.config":"{not json","radet.format":"1"}"#);
    let e = weights::read_config(&p).unwrap_err();
    assert!(matches!(e, candle_radet::Error::Metadata { .. }), "{e}");
    // A checkpoint is not safetensors either.
    let e = weights::read_config(&tiny("checkpoint.pth")).unwrap_err();
    assert!(matches!(e, candle_radet::Error::HeaderLength { .. }), "{e}");
}

// ----------------------------------------------------------------------
// The committed corpus of broken files (tests/data/broken/make_corpus.py):
// one test per file, asserting the exact error kind and that nothing is
// written.

fn corpus(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/broken")
        .join(name)
}

/// Converts a corpus file, expecting an error; checks no output appears.
fn corpus_error(name: &str) -> ConvertError {
    let dir = common::tmpdir(&format!("corpus-{name}"));
    let out = dir.join("out.safetensors");
    let e = convert(&corpus(name), &out, &ConvertOptions::default())
        .expect_err("a broken file must not convert");
    assert_no_output(&dir, &out);
    e
}

macro_rules! broken {
    ($test:ident, $file:literal, $pat:pat $(, $needle:literal)*) => {
        #[test]
        fn $test() {
            let e = corpus_error($file);
            assert!(matches!(e, $pat), "{}: unexpected error kind: {e:?}", $file);
            let msg = e.to_string();
            let _ = &msg;
            $( assert!(msg.contains($needle), "{}: `{msg}` lacks `{}`", $file, $needle); )*
        }
    };
}

broken!(
    corpus_truncated_zip,
    "truncated.zip.pth",
    ConvertError::Truncated { .. },
    "end-of-central-directory"
);
broken!(
    corpus_truncated_legacy,
    "truncated.legacy.pth",
    ConvertError::Truncated { .. },
    "legacy stream"
);
broken!(
    corpus_wrong_magic,
    "wrong-magic.legacy.pth",
    ConvertError::BadMagic { .. },
    "0x1950a86a20f9469cfc6d"
);
broken!(
    corpus_not_a_checkpoint,
    "not-a-checkpoint.pth",
    ConvertError::NotACheckpoint { .. }
);
broken!(
    corpus_empty,
    "empty.pth",
    ConvertError::NotACheckpoint { .. },
    "empty"
);
broken!(
    corpus_zip_without_pickle,
    "zip-without-pickle.zip.pth",
    ConvertError::NotACheckpoint { .. },
    "data.pkl"
);
broken!(
    corpus_unknown_opcode,
    "unknown-opcode.zip.pth",
    ConvertError::UnknownOpcode { opcode: 0xff, .. }
);
broken!(
    corpus_forbidden_global,
    "forbidden-global.zip.pth",
    ConvertError::ForbiddenGlobal { .. },
    "os.system"
);
broken!(
    corpus_forbidden_stack_global,
    "forbidden-stack-global.zip.pth",
    ConvertError::ForbiddenGlobal { .. },
    "builtins.eval"
);
broken!(
    corpus_forbidden_global_legacy,
    "forbidden-global.legacy.pth",
    ConvertError::ForbiddenGlobal { .. },
    "posix.system"
);
broken!(
    corpus_billion_laughs,
    "billion-laughs.zip.pth",
    ConvertError::Layout { .. }
);
broken!(
    corpus_dup_append_bomb_zip,
    "dup-append-bomb.zip.pth",
    ConvertError::Pickle { .. },
    "copied",
    "quadratically"
);
broken!(
    corpus_dup_append_bomb_legacy,
    "dup-append-bomb.legacy.pth",
    ConvertError::Pickle { .. },
    "copied"
);
broken!(
    corpus_deep_nesting,
    "deep-nesting.zip.pth",
    ConvertError::Pickle { .. },
    "nested"
);
broken!(
    corpus_non_contiguous,
    "non-contiguous.zip.pth",
    ConvertError::BadTensor { .. },
    "non-contiguous",
    "backbone.layer4.0.conv1.weight"
);
broken!(
    corpus_overlapping,
    "overlapping.zip.pth",
    ConvertError::BadTensor { .. },
    "overlapping",
    "backbone.layer4.0.conv1.weight"
);
broken!(
    corpus_negative_stride,
    "negative-stride.zip.pth",
    ConvertError::BadTensor { .. },
    "negative stride"
);
broken!(
    corpus_shape_overflow,
    "shape-overflow.zip.pth",
    ConvertError::BadTensor { .. },
    "overflows"
);
broken!(
    corpus_storage_short,
    "storage-short.zip.pth",
    ConvertError::Storage { .. },
    "needs 3 elements"
);
broken!(
    corpus_huge_storage_zip,
    "huge-storage.zip.pth",
    ConvertError::Storage { .. },
    "1000000000000 elements"
);
broken!(
    corpus_huge_storage_legacy,
    "huge-storage.legacy.pth",
    ConvertError::Truncated { .. },
    "4000000000000 bytes"
);
broken!(
    corpus_zip_entry_beyond_file,
    "zip-entry-beyond-file.zip.pth",
    ConvertError::Truncated { .. },
    "beyond the file"
);
broken!(
    corpus_crc_mismatch,
    "crc-mismatch.zip.pth",
    ConvertError::Zip { .. },
    "CRC-32"
);
broken!(
    corpus_other_arch,
    "other-arch.zip.pth",
    ConvertError::Architecture { .. },
    "backbone.conv1.weight",
    "under: conv1, bn1, layer1, layer2, layer3, layer4, fc"
);
broken!(
    corpus_other_head,
    "other-arch-retinanet.zip.pth",
    ConvertError::Architecture { .. },
    "bbox_head.atss_cls.weight"
);
broken!(
    corpus_wrong_shapes,
    "wrong-shapes.zip.pth",
    ConvertError::Weights(candle_radet::Error::TensorMismatch { .. }),
    "missing: neck.fpn_convs.1.conv.bias",
    "unexpected: bbox_head.extra_conv.weight",
    "bbox_head.atss_reg.weight: [5, 2, 3, 3], expected [4, 2, 3, 3]"
);
broken!(
    corpus_nonfinite,
    "nonfinite.zip.pth",
    ConvertError::NonFinite { .. },
    "backbone.layer1.0.conv1.weight",
    "bbox_head.atss_cls.bias",
    "--allow-nonfinite"
);

#[test]
fn corpus_nonfinite_converts_when_allowed() {
    let dir = common::tmpdir("corpus-nonfinite-allowed");
    let out = dir.join("o.safetensors");
    let o = ConvertOptions {
        allow_nonfinite: true,
        ..Default::default()
    };
    convert(&corpus("nonfinite.zip.pth"), &out, &o).unwrap();
    let t = load(&out);
    assert!(common::f32s(&t["backbone.layer1.0.conv1.weight"])[0].is_nan());
    assert_eq!(
        common::f32s(&t["bbox_head.atss_cls.bias"])[1],
        f32::INFINITY
    );
}

#[test]
fn corpus_valid_tiny_zip_and_legacy() {
    let dir = common::tmpdir("corpus-valid");
    let (a, b) = (dir.join("a.safetensors"), dir.join("b.safetensors"));
    let o = ConvertOptions::default();
    let s = convert(&corpus("valid-tiny.zip.pth"), &a, &o).unwrap();
    convert(&corpus("valid-tiny.legacy.pth"), &b, &o).unwrap();
    let c = &s.config;
    assert_eq!((c.backbone.depth, c.backbone.base_channels), (18, 1));
    assert_eq!((c.neck.out_channels, c.head.feat_channels), (2, 2));
    // GroupNorm groups come from the mmcv config text of the checkpoint.
    assert_eq!(c.head.gn_groups, 1);
    // Integer CLASSES become names and BOP category ids.
    assert_eq!(c.classes, vec!["1", "5"]);
    assert_eq!(c.category_ids, Some(vec![1, 5]));
    assert_eq!(s.dropped, 20);
    assert_eq!(&weights::check(&a).unwrap(), c);
    let (ta, tb) = (load(&a), load(&b));
    assert_eq!(ta.len(), 151);
    for (k, v) in &ta {
        assert_eq!(common::f32s(v), common::f32s(&tb[k]), "{k}");
    }
}

fn weights_error(name: &str) -> candle_radet::Error {
    let p = corpus(name);
    match weights::read_config(&p) {
        Err(e) => e,
        Ok(_) => weights::check(&p).expect_err("a broken file must not check"),
    }
}

macro_rules! broken_weights {
    ($test:ident, $file:literal, $pat:pat $(, $needle:literal)*) => {
        #[test]
        fn $test() {
            let e = weights_error($file);
            assert!(matches!(e, $pat), "{}: unexpected error kind: {e:?}", $file);
            let msg = e.to_string();
            let _ = &msg;
            $( assert!(msg.contains($needle), "{}: `{msg}` lacks `{}`", $file, $needle); )*
        }
    };
}

broken_weights!(
    corpus_st_wrong_header_length,
    "wrong-header-length.safetensors",
    candle_radet::Error::HeaderLength { .. }
);
broken_weights!(
    corpus_st_not_our_metadata,
    "not-our-metadata.safetensors",
    candle_radet::Error::Metadata { .. },
    "radet.config"
);
broken_weights!(
    corpus_st_garbled_metadata,
    "garbled-metadata.safetensors",
    candle_radet::Error::Metadata { .. },
    "not a RADet config"
);
broken_weights!(
    corpus_st_invalid_config,
    "invalid-config.safetensors",
    candle_radet::Error::Metadata { .. },
    "depth 42"
);
broken_weights!(
    corpus_st_class_count,
    "class-count.safetensors",
    candle_radet::Error::ClassCount {
        classes: 3,
        head: 2,
        ..
    },
    "bbox_head.atss_cls.weight"
);
broken_weights!(
    corpus_st_truncated,
    "truncated.safetensors",
    candle_radet::Error::NotSafetensors { .. },
    "data bytes"
);

#[test]
fn corpus_st_valid_tiny_checks() {
    let cfg = weights::check(&corpus("valid-tiny.safetensors")).unwrap();
    assert_eq!(cfg.classes, vec!["a", "b"]);
}

/// Replays the fuzz corpora (fuzz/corpus/*, committed) and the broken-file
/// corpus through both fuzz targets' code paths: no input may panic.
#[test]
fn fuzz_corpus_replays_without_panic() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for d in [
        "fuzz/corpus/checkpoint",
        "fuzz/corpus/safetensors",
        "tests/data/broken",
    ] {
        let rd = std::fs::read_dir(root.join(d)).unwrap_or_else(|e| panic!("{d}: {e}"));
        let before = files.len();
        files.extend(rd.map(|e| e.unwrap().path()).filter(|p| p.is_file()));
        assert!(files.len() - before >= 20, "{d}: corpus missing");
    }
    for f in &files {
        let data = std::fs::read(f).unwrap();
        let r = std::panic::catch_unwind(|| {
            if let Ok(ck) = radet_convert::state_dict_from_bytes(data.clone()) {
                let _ = radet_convert::checked_config(&ck, f, &ConvertOptions::default());
            }
            if weights::check_bytes(f, &data).is_ok() {
                let _ = candle_core::safetensors::load_buffer(&data, &Device::Cpu);
            }
        });
        assert!(r.is_ok(), "{} panicked", f.display());
    }
}
