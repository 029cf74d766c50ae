//! `--device auto|cpu|cuda|cuda:N`: one flattened argument for every command that runs a network,
//! resolved once (before any other libtorch call: CUDA must be loaded before libtorch is asked
//! about it) and printed once on stderr.

use std::path::Path;

use anyhow::Context;
use clap::Args;
use dyronet_device::{device_name, DeviceSpec};
use dyronet_router::{Bank, BankFile, Placement};
use tch::Device;

/// The device flag (`#[command(flatten)]` into a command's arguments).
#[derive(Debug, Clone, Args)]
pub struct DeviceArg {
    /// Where the networks run: auto (the first GPU when libtorch's CUDA loads and one is
    /// visible, else the CPU), cpu, cuda (= cuda:0) or cuda:N. `--device cuda` without a usable
    /// GPU is an error naming what is missing. Default auto; under auto a bank branch's own
    /// `device = "..."` is used, an explicit --device overrides every branch.
    #[arg(long, value_name = "auto|cpu|cuda|cuda:N", display_order = 800)]
    pub device: Option<DeviceSpec>,
}

impl DeviceArg {
    /// The spec asked for (auto when not given).
    pub fn spec(&self) -> DeviceSpec {
        self.device.unwrap_or_default()
    }

    /// Resolve, print `device: …` on stderr, return the device.
    pub fn resolve(&self) -> anyhow::Result<Device> {
        let r = dyronet_device::resolve_explained(&self.spec())
            .with_context(|| format!("--device {}", self.spec()))?;
        eprintln!("device: {r}");
        Ok(r.device)
    }

    /// Where a bank's router and branches run: every branch on the resolved device, except that
    /// under auto (no --device given) a branch's own `device = "..."` is used. An explicit
    /// --device that overrides branch devices says so on stderr.
    pub fn placement(
        &self,
        file: &BankFile,
        origin: &str,
        default: Device,
    ) -> anyhow::Result<Placement> {
        let named: Vec<(usize, DeviceSpec)> = file
            .branch
            .iter()
            .enumerate()
            .filter_map(|(i, b)| b.device_spec().map(|d| (i, d)))
            .collect();
        let mut branches = vec![default; file.branch.len()];
        match self.device {
            Some(spec) if spec != DeviceSpec::Auto && !named.is_empty() => {
                let list: Vec<String> = named
                    .iter()
                    .map(|(i, d)| format!("branch {i}: {d}"))
                    .collect();
                eprintln!(
                    "device: --device {spec} overrides the device(s) {origin} names ({})",
                    list.join(", ")
                );
            }
            _ => {
                for (i, spec) in named {
                    let d = dyronet_device::resolve(&spec)
                        .with_context(|| format!("branch {i}: device = \"{spec}\""))?;
                    eprintln!("device: branch {i} on {} (bank file)", device_name(d));
                    branches[i] = d;
                }
            }
        }
        Ok(Placement {
            router: default,
            branches,
        })
    }

    /// Load a bank with this device choice.
    pub fn load_bank(&self, path: &Path) -> anyhow::Result<Bank> {
        // The command's device first: its error is the flag's, not the bank file's.
        let default = self.resolve()?;
        self.load_bank_on(path, default)
    }

    /// [`DeviceArg::load_bank`] with the command's device already resolved (`default`).
    pub fn load_bank_on(&self, path: &Path, default: Device) -> anyhow::Result<Bank> {
        let origin = path.display().to_string();
        Ok(Bank::load_with(path, |file| {
            self.placement(file, &origin, default)
                .map_err(|e| format!("{e:#}"))
        })?)
    }
}
