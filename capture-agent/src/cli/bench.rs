//! `rhocap-agent bench`: per-frame cost and link throughput
//! ([`rhocap_agent::bench`]).

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value_t = 1280)]
    width: u32,
    #[arg(long, default_value_t = 1024)]
    height: u32,
    #[arg(long, default_value_t = 20)]
    frames: usize,
    /// Seconds each link is driven.
    #[arg(long, default_value_t = 2.0)]
    link_secs: f64,
}

pub fn run(args: BenchArgs) -> anyhow::Result<()> {
    let o = rhocap_agent::bench::BenchOptions {
        width: args.width,
        height: args.height,
        frames: args.frames.max(1),
        link_secs: args.link_secs,
        ..Default::default()
    };
    print!("{}", rhocap_agent::bench::run(&o));
    Ok(())
}
