//! Detector families on libtorch with the upstream checkpoint key layouts (SPEC §3).
//!
//! * [`yolox`]: CSPDarknet, PAFPN and the YOLOX / TAL head (same modules in every family).
//! * [`damo`]: DAMO-StreamNet (GiraffeNeckV2 with RepConv + deformable convolution);
//!   [`teacher`]: its distillation teacher, built through the [`zoo`].
//! * Raw outputs → [`yolox::decode`] → [`postprocess`] are three functions.

pub mod damo;
pub mod longshort;
pub mod postprocess;
pub mod scale;
pub mod streamyolo;
pub mod teacher;
pub mod verify;
pub mod yolox;
pub mod zoo;

pub use scale::Scale;

use std::path::PathBuf;

/// Everything that can go wrong in this crate: detecting a spec from a checkpoint, building a model,
/// loading weights, reading and verifying fixtures. Each variant names the key, field, file or
/// value concerned.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    /// The state_dict has none of the family-specific modules.
    #[error("not a YOLOX-family state_dict (no backbone.backbone.stem / head.cls_preds keys)")]
    NotYoloxFamily,
    /// A key the spec detection needs is missing (`what` names it when the key itself is not the
    /// clearest word).
    #[error("no {}", what.unwrap_or(key))]
    MissingKey {
        key: String,
        what: Option<&'static str>,
    },
    /// The dark2 bottleneck count fits no known depth.
    #[error("{bottlenecks} bottlenecks in dark2: not a known depth")]
    UnknownDepth { bottlenecks: usize },
    /// LongShortNet: a long-branch group count with no known frame assignment.
    #[error("{groups} long groups: frame assignment unknown")]
    UnknownLongGroups { groups: usize },
    /// DAMO-StreamNet: the RepConv `(hid, mid)` shapes fit none of the released hidden ratios.
    #[error("GiraffeNeckV2 hidden ratio: RepConv (hid, mid) shapes {shapes:?} fit none of 0.75, 1.0, 0.5")]
    NeckRatio { shapes: Vec<(i64, i64)> },
    /// `ModelSpec::new`: an unknown family name.
    #[error("unknown family {family:?} (yolox, streamyolo, longshortnet)")]
    UnknownFamily { family: String },
    /// `ModelSpec::new`: an unknown scale preset.
    #[error("unknown scale {scale:?} (nano, tiny, s, m, l, nano-fixture)")]
    UnknownScale { scale: String },
    /// `ModelSpec::new`: a scale DAMO-StreamNet has no preset for.
    #[error("DAMO-StreamNet has presets s, m, l (not {scale:?})")]
    DamoScale { scale: String },
    /// A spec without a field its family needs (`branch layout`, `neck layout`).
    #[error("no {field}")]
    MissingSpecField { field: &'static str },
    /// The checkpoint carries no DAMO-StreamNet distillation teacher.
    #[error("the checkpoint holds no distillation teacher (backbone_t.* / head_t.*): DAMO's trainer drops it when saving, so only the files written during training carry it")]
    NoTeacher,
    /// The teacher part of a checkpoint is not a StreamYOLO layout.
    #[error("teacher: expected a StreamYOLO layout, found {family}")]
    TeacherFamily { family: &'static str },
    /// An error in the teacher part of a checkpoint.
    #[error("teacher: {0}")]
    Teacher(Box<DetectorError>),
    /// A file or directory that cannot be read.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A JSON file that does not parse.
    #[error("{}: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// The fixtures root cannot be read.
    #[error("fixtures root {}: {source}", root.display())]
    FixturesRoot {
        root: PathBuf,
        source: std::io::Error,
    },
    /// No fixture of a kind under the fixtures root.
    #[error("no {kind} fixture (a *.manifest.json with \"fixture\": \"{kind}\") under {}", root.display())]
    NoFixture { kind: String, root: PathBuf },
    /// A fixture directory without a manifest.
    #[error("{}: no *.manifest.json", dir.display())]
    NoManifest { dir: PathBuf },
    /// A manifest field that is missing.
    #[error("manifest has no {field}")]
    ManifestMissing { field: String },
    /// A manifest field of the wrong type (`expected`: `a number`, `a string`).
    #[error("manifest {field} is not {expected}")]
    ManifestType {
        field: String,
        expected: &'static str,
    },
    /// A manifest field of the wrong layout (`expected`: the layout it must have).
    #[error("manifest {field} must be {expected}")]
    ManifestLayout {
        field: &'static str,
        expected: &'static str,
    },
    /// A fixture of a family this crate does not build.
    #[error("family {family:?} is not built yet (known: {known:?})")]
    UnbuiltFamily {
        family: String,
        known: &'static [&'static str],
    },
    /// A post-processing fixture's `expected.json` without cases.
    #[error("{} has no cases", path.display())]
    NoCases { path: PathBuf },
    /// A post-processing fixture's `prediction` whose shape is not `[B, A, 5 + num_classes]`.
    #[error("prediction shape {shape:?} does not fit {num_classes} classes")]
    PredictionShape {
        shape: Vec<usize>,
        num_classes: usize,
    },
    /// A stored tensor a check needs is missing from the fixture's tensors file.
    #[error("tensors file has no {key}")]
    MissingTensor { key: String },
    /// Any other fixture inconsistency (the message names the field or file).
    #[error("{0}")]
    Fixture(String),
    #[error(transparent)]
    Ckpt(#[from] dyronet_ckpt::CkptError),
    #[error(transparent)]
    Nn(#[from] dyronet_nn::NnError),
}

#[cfg(test)]
mod tests {
    use super::DetectorError as E;

    /// The messages are the ones the `String` errors carried (the CLI prints them).
    #[test]
    fn messages_name_what_went_wrong() {
        let cases: [(E, &str); 12] = [
            (
                E::MissingKey {
                    key: "backbone.backbone.stem.conv.conv.weight".into(),
                    what: Some("stem conv"),
                },
                "no stem conv",
            ),
            (
                E::MissingKey {
                    key: "head.cls_preds.0.weight".into(),
                    what: None,
                },
                "no head.cls_preds.0.weight",
            ),
            (
                E::UnknownDepth { bottlenecks: 4 },
                "4 bottlenecks in dark2: not a known depth",
            ),
            (
                E::UnknownLongGroups { groups: 3 },
                "3 long groups: frame assignment unknown",
            ),
            (
                E::UnknownFamily {
                    family: "rcnn".into(),
                },
                "unknown family \"rcnn\" (yolox, streamyolo, longshortnet)",
            ),
            (
                E::UnknownScale { scale: "xl".into() },
                "unknown scale \"xl\" (nano, tiny, s, m, l, nano-fixture)",
            ),
            (
                E::DamoScale {
                    scale: "nano".into(),
                },
                "DAMO-StreamNet has presets s, m, l (not \"nano\")",
            ),
            (
                E::MissingSpecField {
                    field: "branch layout",
                },
                "no branch layout",
            ),
            (
                E::Teacher(Box::new(E::UnknownDepth { bottlenecks: 5 })),
                "teacher: 5 bottlenecks in dark2: not a known depth",
            ),
            (
                E::NoFixture {
                    kind: "lora".into(),
                    root: "/f".into(),
                },
                "no lora fixture (a *.manifest.json with \"fixture\": \"lora\") under /f",
            ),
            (
                E::ManifestType {
                    field: "model.scale".into(),
                    expected: "a string",
                },
                "manifest model.scale is not a string",
            ),
            (
                E::NoManifest { dir: "/f/x".into() },
                "/f/x: no *.manifest.json",
            ),
        ];
        let more = [
            (
                E::ManifestLayout {
                    field: "out_channels",
                    expected: "[[[c0, c1, c2], n], ...]",
                },
                "manifest out_channels must be [[[c0, c1, c2], n], ...]",
            ),
            (
                E::UnbuiltFamily {
                    family: "rcnn".into(),
                    known: &["yolox", "damo"],
                },
                "family \"rcnn\" is not built yet (known: [\"yolox\", \"damo\"])",
            ),
            (
                E::NoCases {
                    path: std::path::Path::new("/f/pp").join("expected.json"),
                },
                "/f/pp/expected.json has no cases",
            ),
            (
                E::PredictionShape {
                    shape: vec![1, 2, 9],
                    num_classes: 8,
                },
                "prediction shape [1, 2, 9] does not fit 8 classes",
            ),
        ];
        for (e, want) in cases.into_iter().chain(more) {
            assert_eq!(e.to_string(), want);
        }
    }
}
