//! `rhocap-agent info`: the protocol version and what this build can do.

use rhocap_shared::wire::PROTOCOL_VERSION;

pub fn run() -> anyhow::Result<()> {
    println!("protocol version {PROTOCOL_VERSION}");
    println!("capabilities {:?}", super::capabilities());
    println!(
        "v4l2 {}",
        if cfg!(feature = "v4l") {
            "built in"
        } else {
            "not built (feature v4l)"
        }
    );
    println!(
        "aravis {}",
        if cfg!(feature = "aravis") {
            "built in"
        } else {
            "not built (feature aravis)"
        }
    );
    Ok(())
}
