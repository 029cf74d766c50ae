//! Fuzz the checkpoint reader (.pth zip + restricted unpickler, safetensors) and the sAP-toolkit
//! `<seq>.pkl` reader (restricted unpickler with numpy arrays): arbitrary bytes must give a result
//! or an error, never a panic, a hang or an unbounded allocation.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = dyronet_ckpt::read_bytes(data, "fuzz");
    // The unpickler on its own, without the zip wrapper.
    let _ = dyronet_ckpt::pickle::load(data);
    let _ = dyronet_ckpt::sap::read_sequence_bytes(data, "fuzz");
});
