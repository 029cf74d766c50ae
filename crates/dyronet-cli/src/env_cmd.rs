//! `dyronet env`: the libtorch, CUDA, cuDNN and CPU settings in use (what a bug report needs).

use clap::Args;

#[derive(Debug, Args)]
pub struct EnvArgs {
    /// Print the report as JSON (one object) instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: &EnvArgs) -> anyhow::Result<()> {
    let info = dyronet_device::env_info();
    if a.json {
        let mut v = serde_json::to_value(&info)?;
        if let Some(o) = v.as_object_mut() {
            o.insert("dyronet_version".into(), env!("CARGO_PKG_VERSION").into());
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("dyronet:             {}", env!("CARGO_PKG_VERSION"));
        println!("{info}");
    }
    Ok(())
}

/// `dyronet --version`: the crate version and the libtorch line (cheap: reads the installation's
/// version file, loads no CUDA).
pub fn long_version() -> String {
    let dir = dyronet_device::libtorch_lib_dir()
        .map(|d| d.display().to_string())
        .unwrap_or_else(|| "not found".into());
    format!(
        "{}\nlibtorch {} ({dir})",
        env!("CARGO_PKG_VERSION"),
        dyronet_device::libtorch_version()
    )
}
