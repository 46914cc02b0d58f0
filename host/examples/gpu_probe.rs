fn main() {
    match rhocap_host::recon::gpu::GpuContext::new() {
        Ok(c) => println!(
            "adapter: {} limits 2d {}",
            c.adapter_name(),
            c.limits.max_texture_dimension_2d
        ),
        Err(e) => println!("error: {e}"),
    }
}
