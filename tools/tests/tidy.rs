//! Architecture invariants (see ARCHITECTURE.md), checked on the real
//! dependency graph with `cargo tree` and on the sources.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

/// Names of the crates `package` depends on for normal builds.
fn normal_dependencies(package: &str, features: &[&str]) -> Vec<String> {
    let mut cmd = Command::new(env!("CARGO"));
    cmd.current_dir(workspace()).args([
        "tree",
        "--offline",
        "--locked",
        "-e",
        "normal",
        "--prefix",
        "none",
        "--format",
        "{p}",
        "-p",
        package,
    ]);
    cmd.args(features);
    let out = cmd.output().expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree -p {package}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_owned))
        .collect()
}

fn check_absent(package: &str, features: &[&str], forbidden: &[&str]) {
    let deps = normal_dependencies(package, features);
    assert!(deps.len() > 1, "{package}: cargo tree listed nothing");
    for f in forbidden {
        assert!(
            !deps.iter().any(|d| d == f),
            "{package} must not depend on {f} (ARCHITECTURE.md); it does"
        );
    }
}

#[test]
fn the_agent_never_links_the_gpu_or_the_host() {
    check_absent(
        "rhocap-agent",
        &[],
        &[
            "wgpu",
            "wgpu-core",
            "naga",
            "rhocap-host",
            "obvhs",
            "exr",
            "tobj",
            // Camera stacks are features: the default build needs neither
            // libclang nor Aravis.
            "v4l",
            "v4l2-sys-mit",
            "aravis",
            "aravis-sys",
        ],
    );
}

#[test]
fn the_host_knows_no_camera_stack() {
    check_absent(
        "rhocap-host",
        &[],
        &[
            "v4l",
            "v4l2-sys-mit",
            "aravis",
            "aravis-sys",
            "rhocap-agent",
            "rhocap-tools",
            // Markers are found on the board: poses arrive as PoseV1.
            "apriltag",
            "apriltag-sys",
        ],
    );
}

#[test]
fn the_protocol_crate_depends_on_no_io_crate() {
    // Its whole dependency set, without std: what both ends may share.
    let deps = normal_dependencies("rhocap-shared", &["--no-default-features"]);
    let allowed = [
        "rhocap-shared",
        "serde",
        "serde_core",
        "serde_derive",
        "postcard",
        "cobs",
        "crc",
        "crc-catalog",
        "half",
        "glam",
        "libm",
        "cfg-if",
        "heapless",
        "hash32",
        "byteorder",
        "stable_deref_trait",
        "embedded-io",
        "proc-macro2",
        "quote",
        "syn",
        "unicode-ident",
        "thiserror",
        "thiserror-impl",
        "zerocopy",
        "zerocopy-derive",
        "crunchy",
    ];
    for d in &deps {
        assert!(
            allowed.contains(&d.as_str()),
            "rhocap-shared depends on {d}: not on the list of I/O-free crates in tidy.rs"
        );
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    if dir.is_file() {
        out.push(dir.to_owned());
        return;
    }
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// No file in `dir` mentions any of `needles` outside comments.
fn check_sources(dir: &str, needles: &[&str], why: &str) {
    let mut files = Vec::new();
    rust_files(&workspace().join(dir), &mut files);
    assert!(!files.is_empty(), "{dir}: no sources");
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        // Unit tests may read fixtures; the rule is about the code they test.
        let code_part = text.split("#[cfg(test)]").next().unwrap_or("");
        for (i, line) in code_part.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for n in needles {
                assert!(!code.contains(n), "{}:{}: `{n}`: {why}", f.display(), i + 1);
            }
        }
    }
}

#[test]
fn shared_does_no_io() {
    check_sources(
        "shared/src",
        &[
            "std::fs",
            "std::net",
            "std::io",
            "std::thread",
            "std::process",
            "std::time::Instant",
        ],
        "shared does no I/O and has no threads",
    );
}

#[test]
fn recon_reads_no_files() {
    check_sources(
        "host/src/recon",
        &[
            "std::fs",
            "File::",
            "read_exr",
            "write_exr",
            "load_obj",
            "read_capture",
        ],
        "only ingest and output touch files",
    );
}

#[test]
fn the_protocol_crate_builds_without_std() {
    let out = Command::new(env!("CARGO"))
        .current_dir(workspace())
        .args([
            "check",
            "--offline",
            "--locked",
            "-p",
            "rhocap-shared",
            "--no-default-features",
            "--target-dir",
        ])
        .arg(workspace().join("target/tidy-no-std"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Every source file of the workspace's crates (not `target`).
fn workspace_sources() -> Vec<PathBuf> {
    let mut files = Vec::new();
    for dir in [
        "shared/src",
        "host/src",
        "capture-agent/src",
        "tools/src",
        "tools/tests",
        "hil-tests/src",
        "hil-tests/tests",
    ] {
        rust_files(&workspace().join(dir), &mut files);
    }
    assert!(files.len() > 50, "only {} sources found", files.len());
    files.sort();
    files
}

fn relative(p: &Path) -> String {
    p.strip_prefix(workspace()).unwrap().display().to_string()
}

/// GPU types are `#[repr(C)]`, and WGSL's layout rules can pad where Rust's
/// do not: each such type's size is asserted at compile time in its file
/// (`const _: () = assert!(std::mem::size_of::<T>() == N);`), so a field
/// added on one side only is a build error, not garbage on the GPU.
#[test]
fn every_repr_c_type_has_a_size_assertion() {
    let mut types = 0;
    for f in workspace_sources() {
        let text = std::fs::read_to_string(&f).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            if line.trim() != "#[repr(C)]" {
                continue;
            }
            // The item after the attributes.
            let item = lines[i + 1..]
                .iter()
                .find(|l| !l.trim_start().starts_with("#["))
                .unwrap_or(&"");
            let Some(name) = item
                .split_whitespace()
                .skip_while(|w| *w != "struct")
                .nth(1)
                .map(|n| n.trim_end_matches(['{', ';']).to_owned())
            else {
                continue;
            };
            types += 1;
            let assertion = format!("const _: () = assert!(std::mem::size_of::<{name}>() ==");
            assert!(
                text.contains(&assertion),
                "{}:{}: `{name}` is #[repr(C)] without `{assertion} N);` in its file (ARCHITECTURE.md)",
                relative(&f),
                i + 1
            );
        }
    }
    assert!(
        types >= 10,
        "only {types} #[repr(C)] types found: the scan is broken"
    );
}

/// `unsafe` is denied workspace-wide; the files that allow it are the ones
/// ARCHITECTURE.md lists, each with the reason there, and no others.
#[test]
fn unsafe_code_is_allowed_only_where_architecture_md_says() {
    // Spelled in two pieces so that this file is not one of them.
    const ALLOW_UNSAFE: &str = concat!("allow(", "unsafe_code)");
    let doc = std::fs::read_to_string(workspace().join("ARCHITECTURE.md")).unwrap();
    let listed: Vec<String> = doc
        .lines()
        .skip_while(|l| !l.contains("<!-- unsafe-allowed -->"))
        .skip(1)
        .take_while(|l| l.starts_with("  - `"))
        .map(|l| {
            l.trim_start_matches("  - `")
                .split('`')
                .next()
                .unwrap()
                .to_owned()
        })
        .collect();
    assert!(
        !listed.is_empty(),
        "ARCHITECTURE.md has no list after <!-- unsafe-allowed -->"
    );
    let allowing: Vec<String> = workspace_sources()
        .iter()
        .filter(|f| {
            std::fs::read_to_string(f)
                .unwrap()
                .lines()
                .any(|l| l.split("//").next().unwrap_or("").contains(ALLOW_UNSAFE))
        })
        .map(|f| relative(f))
        .collect();
    for f in &allowing {
        assert!(
            listed.contains(f),
            "{f} allows unsafe_code but ARCHITECTURE.md does not list it"
        );
    }
    for f in &listed {
        assert!(
            allowing.contains(f),
            "ARCHITECTURE.md lists {f}, which does not allow unsafe_code"
        );
    }
}

/// Data flows one way: the entrances (`ingest`) know nothing of the frame
/// loop that consumes them, the GPU backend takes nothing from the CPU
/// backend (what both need lives in `recon`), and `render` takes nothing
/// from `recon`. `ingest/entrances.rs` is a test module that drives the
/// pipeline through every entrance, so it may.
#[test]
fn imports_run_one_way_between_the_rooms() {
    // The layers of ARCHITECTURE.md's drawing: below the pipeline,
    // nothing imports it, the command line or the window; the middle row
    // (live → ingest; output → ingest, recon) has no cycle; the bottom
    // (eval, scene, lighting, render, image) imports none of them.
    const ABOVE: [&str; 3] = ["crate::pipeline", "crate::cli", "crate::view"];
    const MIDDLE: [&str; 4] = [
        "crate::recon",
        "crate::ingest",
        "crate::live",
        "crate::output",
    ];
    let bottom: Vec<&str> = ABOVE.iter().chain(&MIDDLE).copied().collect();
    let rules: [(&str, &[&str], &[&str]); 12] = [
        (
            "host/src/ingest",
            &[ABOVE[0], ABOVE[1], ABOVE[2], "crate::live", "crate::output"],
            &["entrances.rs"],
        ),
        (
            "host/src/recon",
            &[
                ABOVE[0],
                ABOVE[1],
                ABOVE[2],
                "crate::ingest",
                "crate::live",
                "crate::output",
            ],
            &[],
        ),
        (
            "host/src/output",
            &[ABOVE[0], ABOVE[1], ABOVE[2], "crate::live"],
            &[],
        ),
        (
            "host/src/live",
            &[ABOVE[0], ABOVE[1], ABOVE[2], "crate::output"],
            &[],
        ),
        ("host/src/eval", &bottom[..], &[]),
        ("host/src/scene", &bottom[..], &[]),
        ("host/src/lighting", &bottom[..], &[]),
        ("host/src/render", &bottom[..], &[]),
        ("host/src/image.rs", &bottom[..], &[]),
        ("host/src/recon/gpu", &["super::cpu", "recon::cpu"], &[]),
        // The window sees snapshots, never a backend or the command line.
        (
            "host/src/view",
            &["recon::cpu", "recon::gpu", "crate::cli", "crate::live"],
            &[],
        ),
        // The application layer sits above the library, not inside it.
        (
            "host/src/pipeline.rs",
            &["crate::cli", "crate::live", "crate::view"],
            &[],
        ),
    ];
    for (dir, needles, test_modules) in rules {
        let mut files = Vec::new();
        rust_files(&workspace().join(dir), &mut files);
        assert!(!files.is_empty(), "{dir}: no sources");
        for f in files {
            if test_modules.iter().any(|m| f.ends_with(m)) {
                continue;
            }
            let text = std::fs::read_to_string(&f).unwrap();
            let code_part = text.split("#[cfg(test)]").next().unwrap_or("");
            for (i, line) in code_part.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                for n in needles {
                    assert!(
                        !code.contains(n),
                        "{}:{}: `{n}`: imports run one way (ARCHITECTURE.md)",
                        relative(&f),
                        i + 1
                    );
                }
            }
        }
    }
}

/// thiserror in the libraries, anyhow only where a program reports errors
/// to a person (ARCHITECTURE.md, "Errors").
#[test]
fn anyhow_lives_only_in_the_application_layers() {
    let layers: [(&str, &[&str]); 3] = [
        ("host/src", &["host/src/cli/", "host/src/main.rs"]),
        (
            "capture-agent/src",
            &["capture-agent/src/cli/", "capture-agent/src/main.rs"],
        ),
        // The synthesizer is a library the tests call; the programs are
        // `main` and the demo.
        ("tools/src", &["tools/src/main.rs", "tools/src/demo.rs"]),
    ];
    for (dir, application) in layers {
        let mut files = Vec::new();
        rust_files(&workspace().join(dir), &mut files);
        assert!(!files.is_empty(), "{dir}: no sources");
        for f in files {
            let rel = relative(&f);
            if application.iter().any(|a| rel.starts_with(a)) {
                continue;
            }
            let text = std::fs::read_to_string(&f).unwrap();
            let code_part = text.split("#[cfg(test)]").next().unwrap_or("");
            for (i, line) in code_part.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                assert!(
                    !code.contains("anyhow"),
                    "{rel}:{}: anyhow belongs to the application layer ({}), \
                     a library returns thiserror errors",
                    i + 1,
                    application.join(", ")
                );
            }
        }
    }
}
