//! The distillation teacher of DAMO-StreamNet training checkpoints (SPEC §4.6): built through the
//! zoo's [`ModelSpec`] as the StreamYOLO model it is. A module of its own so that [`crate::damo`]
//! (which the zoo builds) does not import the zoo back.

use dyronet_ckpt::Checkpoint;
use tch::{nn, Device};

use crate::damo::split_teacher;
use crate::streamyolo::StreamYolo;
use crate::zoo::{Family, ModelSpec};
use crate::DetectorError;

/// The distillation teacher of a DAMO-StreamNet training checkpoint, built as the StreamYOLO
/// "still" model it is (L in every released config; the scale is read from its keys) and loaded
/// strictly. Used frozen, in eval mode, on the future frame (SPEC §4.6).
pub fn load_teacher(
    ck: &Checkpoint,
    device: Device,
) -> Result<(StreamYolo, ModelSpec, nn::VarStore), DetectorError> {
    let (_, teacher) = split_teacher(ck);
    let t = teacher.ok_or(DetectorError::NoTeacher)?;
    let spec = ModelSpec::from_checkpoint(&t).map_err(|e| DetectorError::Teacher(Box::new(e)))?;
    if spec.family != Family::StreamYolo {
        return Err(DetectorError::TeacherFamily {
            family: spec.family.name(),
        });
    }
    let mut vs = nn::VarStore::new(device);
    let model = StreamYolo::new(&vs.root(), spec.scale, spec.num_classes);
    dyronet_nn::load_checkpoint(&mut vs, &t, true)
        .map_err(|e| DetectorError::Teacher(Box::new(e.into())))?;
    Ok((model, spec, vs))
}
