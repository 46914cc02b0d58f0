//! `rhocap-agent check --rig RIG.toml`: every camera of the rig opened, one
//! frame of each grabbed, a line per finding; exit status 1 when anything
//! is wrong (each problem names the rig file and the field).

use rhocap_agent::rig::Rig;
use rhocap_agent::rig::check::check;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// The rig file (docs/rig-file.md).
    #[arg(long, value_name = "RIG.toml")]
    rig: PathBuf,
}

pub fn run(args: CheckArgs) -> anyhow::Result<()> {
    let rig = Rig::load(&args.rig)?;
    let report = check(&rig);
    print!("{report}");
    let problems = report.problems().count();
    anyhow::ensure!(
        problems == 0,
        "{}: {problems} problem{} (above)",
        rig.path.display(),
        if problems == 1 { "" } else { "s" }
    );
    Ok(())
}
