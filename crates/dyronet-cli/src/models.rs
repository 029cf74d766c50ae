//! `dyronet verify`, `dyronet weights inspect` and `dyronet weights convert`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use dyronet_ckpt::Format;
use dyronet_detectors::verify::{
    manifest_of, tolerance, verify_postprocess, verify_with, weights_files, Tolerance,
};
use dyronet_detectors::zoo::ModelSpec;
use dyronet_train::loss_verify::{verify_loss, LossCheck};

use crate::report::write_json;

#[derive(Debug, Args)]
pub struct VerifyArgs {
    /// A fixture directory: a model fixture (one `*.manifest.json`, its checkpoint(s) and tensors
    /// file) or a post-processing fixture (`expected.json` + `postprocess.safetensors`).
    pub fixture_dir: PathBuf,
    /// Only this weights file of the fixture (default: every one the manifest names).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<String>,
    /// Write every check as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    /// The model's inference form. f32 (fused or --no-fuse) is held to the parity tolerance;
    /// bf16 / f16 report each tensor's max abs / relative error and relative RMS error against a
    /// looser sanity bound (max |a-b| <= 1.0 (bf16) or 0.25 (f16) times the tensor's largest
    /// |value|; detection sets reported, not judged).
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// List a checkpoint's tensors (.pth or .safetensors): keys, shapes, dtypes, element counts,
    /// and the family and scale its keys and shapes indicate. Nothing in the file is executed.
    #[command(after_long_help = "Examples:
  dyronet weights inspect streamyolo_s.pth
  dyronet weights inspect runs/nano/model.safetensors --all")]
    Inspect(InspectArgs),
    /// Rewrite a checkpoint (.pth or .safetensors) as .safetensors with the same keys, optionally
    /// storing floating-point tensors as float16 (half the size; every loader here reads it back
    /// as float32). The .pth's scalar entries (start_epoch, best_ap, ...) become metadata; the
    /// optimizer state is dropped. Nothing in the input is executed.
    #[command(after_long_help = "Examples:
  dyronet weights convert streamyolo_s.pth streamyolo_s.safetensors
  dyronet weights convert runs/tiny/model.safetensors tiny_f16.safetensors --dtype f16")]
    Convert(ConvertArgs),
}

#[derive(Debug, Args)]
pub struct ConvertArgs {
    pub input: PathBuf,
    /// Output .safetensors (written atomically; an existing file is replaced).
    pub output: PathBuf,
    /// Floating-point storage: keep (as in the input), f32 or f16.
    #[arg(long, default_value = "keep", value_parser = ["keep", "f32", "f16"])]
    pub dtype: String,
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    pub checkpoint: PathBuf,
    /// Print every key (default: a summary by top-level module).
    #[arg(long)]
    pub all: bool,
}

pub fn run_verify(a: &VerifyArgs) -> anyhow::Result<()> {
    if a.fixture_dir.join("postprocess.safetensors").is_file()
        && a.fixture_dir.join("expected.json").is_file()
    {
        let r = verify_postprocess(&a.fixture_dir)?;
        return finish(a, &[r]);
    }
    let (manifest, m) = manifest_of(&a.fixture_dir)?;
    // The model checks run on the device; the loss checks stay on the CPU.
    let device = a.device.resolve()?;
    let files = match &a.weights {
        Some(w) => vec![w.clone()],
        None => weights_files(&a.fixture_dir, &m),
    };
    anyhow::ensure!(
        !files.is_empty(),
        "{}: names no existing checkpoint",
        manifest.display()
    );
    let mut reports = Vec::new();
    for w in &files {
        reports.push(
            verify_with(&a.fixture_dir, &m, w, a.precision.inference(), device)
                .with_context(|| format!("verifying {} with {w}", a.fixture_dir.display()))?,
        );
        // The manifest's loss data: SimOTA assignments and every loss component (SPEC §4).
        match verify_loss(&a.fixture_dir, &m, w)
            .with_context(|| format!("checking the loss of {} with {w}", a.fixture_dir.display()))?
        {
            LossCheck::Checked(r) => reports.push(r),
            LossCheck::NotCovered(why) => println!("(loss not covered by this fixture: {why})"),
            LossCheck::Absent => {}
        }
    }
    finish(a, &reports)
}

/// Print every report's checks, write the JSON, and fail if anything failed.
fn finish(a: &VerifyArgs, reports: &[dyronet_detectors::verify::Report]) -> anyhow::Result<()> {
    let mut bad = 0;
    for r in reports {
        println!("== {} ({}) with {}", r.fixture, r.family, r.weights);
        if let Some(i) = &r.inference {
            println!(
                "precision {}{}; tolerance: {}",
                i.precision,
                if i.fused { " (fused)" } else { " (unfused)" },
                i.tolerance
            );
        }
        println!(
            "{:<56} {:>12} {:>12}  result",
            "tensor", "max abs err", "max rel err"
        );
        for c in &r.checks {
            println!(
                "{:<56} {:>12.3e} {:>12.3e}  {}{}",
                c.name,
                c.max_abs_err,
                c.max_rel_err,
                if c.ok { "ok" } else { "FAIL" },
                c.note
                    .as_deref()
                    .map(|n| format!("  {n}"))
                    .unwrap_or_default()
            );
        }
        for n in &r.not_compared {
            println!(
                "{n:<56} {:>12} {:>12}  FAIL  stored but not produced",
                "-", "-"
            );
        }
        let f = r.failures().len();
        println!("{} checks, {} failures\n", r.checks.len(), f);
        bad += f;
    }
    if let Some(out) = &a.json {
        write_json(out, &serde_json::to_value(reports)?)?;
    }
    anyhow::ensure!(bad == 0, "{bad} check(s) failed");
    if let tol @ Tolerance::Scale { .. } = tolerance(a.precision.precision) {
        println!(
            "OK in {}: every stored tensor within the reduced-precision bound ({tol})",
            a.precision.inference()
        );
        return Ok(());
    }
    println!(
        "OK: every stored tensor within tolerance (|a-b| <= 1e-3 + 1e-4|b|; decoded boxes: that bound \
         on the undecoded values carried through decode; detections: matched sets, a difference only \
         where the sets show a near-tie in order, at the threshold, in NMS or between classes; loss: \
         SimOTA assignments identical except at near-ties our numbers show, components within 1e-4 \
         relative)"
    );
    Ok(())
}

/// Family and scale from the keys and shapes (stem width, CSP depth, depthwise convs,
/// family-specific modules), as `dyronet detect` builds it.
fn detect(ck: &dyronet_ckpt::Checkpoint) -> String {
    match ModelSpec::from_checkpoint(ck) {
        Err(e) => format!("unknown ({e})"),
        Ok(spec) => {
            let scale = match spec.scale.name() {
                Some(n) => n.to_string(),
                None => format!(
                    "custom (depth {}, width {}{})",
                    spec.scale.depth,
                    spec.scale.width,
                    if spec.scale.depthwise {
                        ", depthwise"
                    } else {
                        ""
                    }
                ),
            };
            let layout = spec
                .longshort
                .map(|c| format!(", fusion {:?}, long groups {:?}", c.merge, c.long))
                .unwrap_or_default();
            let teacher = ck
                .tensors
                .iter()
                .filter(|(k, _)| dyronet_detectors::damo::is_teacher_key(k))
                .count();
            let teacher = if teacher > 0 {
                format!(
                    "; plus {teacher} distillation-teacher tensors (backbone_t.* / head_t.*, a \
                     StreamYOLO \"still\" model; set aside when the student loads)"
                )
            } else {
                String::new()
            };
            format!(
                "{}, scale {scale}, {} classes{layout}{teacher}",
                spec.family.name(),
                spec.num_classes
            )
        }
    }
}

fn run_convert(a: &ConvertArgs) -> anyhow::Result<()> {
    let ck = dyronet_ckpt::read(&a.input)?;
    let dtype = match a.dtype.as_str() {
        "f16" => Some(dyronet_ckpt::DType::F16),
        "f32" => Some(dyronet_ckpt::DType::F32),
        _ => None,
    };
    // A tensor with finite values beyond float16's range (|x| > 65504, e.g. a BatchNorm running
    // variance) would turn into infinities: it stays in its own precision.
    let mut kept = Vec::new();
    let tensors: Vec<(String, dyronet_ckpt::RawTensor)> = ck
        .tensors
        .iter()
        .map(|(k, t)| {
            let out = match dtype {
                None => t.clone(),
                Some(dyronet_ckpt::DType::F16)
                    if t.is_float()
                        && t.to_f32()
                            .iter()
                            .any(|x| x.is_finite() && x.abs() > 65504.0) =>
                {
                    kept.push(k.clone());
                    t.clone()
                }
                Some(d) => t.with_float_dtype(d),
            };
            (k.clone(), out)
        })
        .collect();
    if !kept.is_empty() {
        eprintln!(
            "kept {} tensor(s) in their own precision: values beyond float16's range (|x| > 65504): {}",
            kept.len(),
            kept.join(", ")
        );
    }
    let mut meta = ck.meta.clone();
    meta.remove("optimizer");
    meta.insert("converted_from".into(), a.input.display().to_string());
    dyronet_ckpt::write_safetensors(&a.output, &tensors, &meta)?;
    let bytes = |p: &std::path::Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
    println!(
        "{} -> {}: {} tensors, {} floating-point elements, {:.1} MB -> {:.1} MB",
        a.input.display(),
        a.output.display(),
        tensors.len(),
        ck.num_float_elements(),
        bytes(&a.input) as f64 / 1e6,
        bytes(&a.output) as f64 / 1e6
    );
    Ok(())
}

pub fn run_weights(cmd: &WeightsCommand) -> anyhow::Result<()> {
    let a = match cmd {
        WeightsCommand::Inspect(a) => a,
        WeightsCommand::Convert(c) => return run_convert(c),
    };
    let ck = dyronet_ckpt::read(&a.checkpoint)?;
    let fmt = match &ck.format {
        Format::Pth { container: Some(c) } => {
            format!(".pth (torch.save zip), state_dict under \"{c}\"")
        }
        Format::Pth { container: None } => ".pth (torch.save zip), bare state_dict".into(),
        Format::Safetensors => ".safetensors".into(),
    };
    println!("{}: {fmt}", a.checkpoint.display());
    for (k, v) in &ck.meta {
        println!("  {k}: {v}");
    }
    println!(
        "  {} tensors, {} floating-point elements",
        ck.tensors.len(),
        ck.num_float_elements()
    );
    println!("  detected: {}", detect(&ck));
    if a.all {
        for (k, t) in &ck.tensors {
            println!("  {k:<70} {:<6} {:?}", t.dtype.torch_name(), t.shape);
        }
    } else {
        let mut groups: BTreeMap<String, (usize, usize)> = BTreeMap::new();
        for (k, t) in &ck.tensors {
            let top = k.split('.').take(2).collect::<Vec<_>>().join(".");
            let g = groups.entry(top).or_default();
            g.0 += 1;
            g.1 += t.numel();
        }
        println!("  {:<40} {:>6} {:>12}", "module", "keys", "elements");
        for (g, (n, e)) in groups {
            println!("  {g:<40} {n:>6} {e:>12}");
        }
        println!("  (--all lists every key)");
    }
    Ok(())
}
