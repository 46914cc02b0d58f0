//! `rhocap-tools fuzz`: an in-process, deterministic fuzz driver on stable
//! Rust for the decoders and loaders that take outside bytes.
//!
//! Each iteration either generates a fresh input — seeded PRNG bytes read
//! through [`arbitrary::Unstructured`] into well-formed-but-hostile
//! structures (wire messages, recordings, capture.json documents,
//! calibrations), encoded with the real encoders — or mutates an entry of
//! a small in-memory corpus (bit flips, byte inserts and deletes, repeats,
//! splices of two entries, cuts, injected delimiters, lying varints,
//! payloads re-framed with a correct CRC, JSON tokens replaced). An input
//! joins the corpus when it reaches an outcome no earlier input reached
//! (a message variant decoded, an error kind, a rejection reason, a count's
//! order of magnitude): a cheap stand-in for coverage.
//!
//! Every iteration runs under `catch_unwind` with a panic hook that only
//! records the message; a panic is reported with target, seed, iteration
//! and input, and the run fails at the end. So does a memory high-water
//! mark (VmHWM) above `--max-rss-mib`.

mod generators;
mod mutate;
mod targets;

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;
use targets::{Exec, Target};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TargetName {
    /// Framed stream → frame decoder → envelopes → live assembler.
    Wire,
    /// Recording file → recording decoder → whole-file assembler, and the
    /// host's recording reader.
    Recording,
    /// capture.json + tiny EXR/OBJ files → capture reader, frame loading.
    Capture,
    /// Calibration → validate, project/unproject, CPU reconstruction.
    Calibration,
    /// Every target, one after the other.
    All,
}

impl TargetName {
    fn name(self) -> &'static str {
        match self {
            Self::Wire => "wire",
            Self::Recording => "recording",
            Self::Capture => "capture",
            Self::Calibration => "calibration",
            Self::All => "all",
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct FuzzArgs {
    /// What to fuzz.
    #[arg(value_enum, required = true)]
    pub targets: Vec<TargetName>,
    /// Inputs per target.
    #[arg(long, default_value_t = 100_000)]
    pub iterations: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write the input of each distinct panic to this folder.
    #[arg(long)]
    pub crashes: Option<PathBuf>,
    /// Fail when the memory high-water mark (VmHWM) exceeds this, MiB.
    #[arg(long, default_value_t = 1024)]
    pub max_rss_mib: u64,
    /// Calibration target: run the CPU reconstruction on every Nth
    /// calibration that validates.
    #[arg(long, default_value_t = 8)]
    pub recon_every: u64,
    /// Run one saved input (a file written under --crashes) through the
    /// single target given, with the panic hook left as it is.
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// Also write the summary as JSON to this file.
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum FuzzError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing the fixture files: {0}")]
    Fixture(String),
    #[error("--replay takes exactly one target (not `all`)")]
    ReplayTarget,
    #[error("--iterations must be at least 1")]
    NoIterations,
}

/// One distinct panic (by message and location, digits aside).
#[derive(Clone, Debug, Serialize)]
pub struct Crash {
    pub message: String,
    pub first_iteration: u64,
    pub count: u64,
    /// The first input, hex (the first 256 bytes).
    pub input_hex: String,
    pub input_len: usize,
    /// Where the whole input was written (--crashes).
    pub file: Option<PathBuf>,
}

#[derive(Clone, Debug, Serialize)]
pub struct TargetReport {
    pub target: String,
    pub seed: u64,
    pub inputs: u64,
    /// Inputs that got past the first decoder (see the counters for how far).
    pub accepted: u64,
    pub rejected: u64,
    pub panics: u64,
    pub crashes: Vec<Crash>,
    pub corpus: usize,
    pub outcomes: usize,
    pub seconds: f64,
    pub counters: BTreeMap<String, u64>,
    pub note: String,
    /// The process's memory high-water mark after this target, MiB.
    pub vm_hwm_mib: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct FuzzReport {
    pub targets: Vec<TargetReport>,
    pub vm_hwm_mib: Option<f64>,
    pub max_rss_mib: u64,
    pub within_memory_bound: bool,
    pub panics: u64,
}

impl FuzzReport {
    pub fn ok(&self) -> bool {
        self.panics == 0 && self.within_memory_bound
    }
}

/// The process's peak resident set (VmHWM), MiB; None off Linux.
fn vm_hwm_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// The last panic's message and location, recorded by the quiet hook.
static LAST_PANIC: Mutex<Option<String>> = Mutex::new(None);

fn quiet_hook(info: &std::panic::PanicHookInfo<'_>) {
    let payload = info.payload();
    let message = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(non-string panic payload)".to_owned());
    let location = info
        .location()
        .map(|l| format!("{}:{}:{}", l.file(), l.line(), l.column()))
        .unwrap_or_default();
    if let Ok(mut last) = LAST_PANIC.lock() {
        *last = Some(format!("{message} (at {location})"));
    }
}

fn make_target(name: TargetName, args: &FuzzArgs) -> Result<Box<dyn Target>, FuzzError> {
    Ok(match name {
        TargetName::Wire => Box::new(targets::Wire),
        TargetName::Recording => Box::new(targets::Recording::new()?),
        TargetName::Capture => Box::new(targets::Capture::new()?),
        TargetName::Calibration => Box::new(targets::CalibrationTarget::new(args.recon_every)),
        TargetName::All => unreachable!("expanded before"),
    })
}

const CORPUS_MAX: usize = 512;
const OUTCOMES_MAX: usize = 1 << 16;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The panic's identity: its text without digits (indices, sizes vary).
fn signature(message: &str) -> String {
    message.chars().filter(|c| !c.is_ascii_digit()).collect()
}

fn fuzz_target(name: TargetName, args: &FuzzArgs) -> Result<TargetReport, FuzzError> {
    let mut target = make_target(name, args)?;
    let names = target.counters();
    let salt = name as u64 + 1;
    let mut rng = SmallRng::seed_from_u64(args.seed ^ salt.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let mut campaign = Campaign::new(names.len());
    let start = Instant::now();
    for iteration in 0..args.iterations {
        let input = campaign.next_input(target.as_mut(), &mut rng);
        let mut x = Exec::new(names);
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| target.execute(&input, &mut x)));
        match result {
            Ok(()) => campaign.record_run(&x, input, &mut rng),
            Err(_) => campaign.record_panic(target.as_ref(), name, args, iteration, &input)?,
        }
    }
    let Campaign {
        corpus,
        outcomes,
        totals,
        accepted,
        panics,
        crashes,
    } = campaign;
    Ok(TargetReport {
        target: name.name().to_owned(),
        seed: args.seed,
        inputs: args.iterations,
        accepted,
        rejected: args.iterations - accepted - panics,
        panics,
        crashes: crashes.into_iter().map(|(_, c)| c).collect(),
        corpus: corpus.len(),
        outcomes: outcomes.len(),
        seconds: start.elapsed().as_secs_f64(),
        counters: names
            .iter()
            .zip(totals)
            .map(|(n, v)| ((*n).to_owned(), v))
            .collect(),
        note: target.note(),
        vm_hwm_mib: vm_hwm_mib(),
    })
}

/// One target's campaign so far: the corpus it mutates, the outcomes seen,
/// the tallies and the distinct panics.
struct Campaign {
    corpus: Vec<Vec<u8>>,
    outcomes: HashSet<u64>,
    /// Per counter of the target, summed over the inputs that ran.
    totals: Vec<u64>,
    accepted: u64,
    panics: u64,
    /// By signature, in the order first seen.
    crashes: Vec<(String, Crash)>,
}

impl Campaign {
    fn new(counters: usize) -> Self {
        Self {
            corpus: Vec::new(),
            outcomes: HashSet::new(),
            totals: vec![0; counters],
            accepted: 0,
            panics: 0,
            crashes: Vec::new(),
        }
    }

    /// A fresh input (sometimes mutated) half the time, otherwise a corpus
    /// entry mutated with another spliced in.
    fn next_input(&self, target: &mut dyn Target, rng: &mut SmallRng) -> Vec<u8> {
        let corpus = &self.corpus;
        if corpus.is_empty() || rng.random_ratio(1, 2) {
            let mut fresh = target.generate(rng);
            if rng.random_ratio(1, 4) {
                target.mutate(rng, &mut fresh, &[]);
            }
            fresh
        } else {
            let mut input = corpus[rng.random_range(0..corpus.len())].clone();
            let other = &corpus[rng.random_range(0..corpus.len())];
            target.mutate(rng, &mut input, other);
            input
        }
    }

    /// Tallies a run that did not panic; its input joins the corpus (or
    /// replaces a random entry of a full one) when it reached a new outcome.
    fn record_run(&mut self, x: &Exec, input: Vec<u8>, rng: &mut SmallRng) {
        self.accepted += u64::from(x.accepted);
        for (t, c) in self.totals.iter_mut().zip(&x.counts) {
            *t += c;
        }
        let mut new = false;
        for f in &x.features {
            if self.outcomes.len() < OUTCOMES_MAX && self.outcomes.insert(*f) {
                new = true;
            }
        }
        if new {
            if self.corpus.len() < CORPUS_MAX {
                self.corpus.push(input);
            } else {
                let i = rng.random_range(0..self.corpus.len());
                self.corpus[i] = input;
            }
        }
    }

    /// Counts a panic; the first of its signature is reported on stderr,
    /// its input written under `--crashes`, and kept for the report.
    fn record_panic(
        &mut self,
        target: &dyn Target,
        name: TargetName,
        args: &FuzzArgs,
        iteration: u64,
        input: &[u8],
    ) -> Result<(), FuzzError> {
        self.panics += 1;
        let message = LAST_PANIC
            .lock()
            .ok()
            .and_then(|mut m| m.take())
            .unwrap_or_else(|| "(no message)".to_owned());
        let sig = signature(&message);
        if let Some((_, c)) = self.crashes.iter_mut().find(|(s, _)| *s == sig) {
            c.count += 1;
            return Ok(());
        }
        let file = match &args.crashes {
            None => None,
            Some(dir) => Some(write_crash_input(dir, name, args.seed, iteration, input)?),
        };
        let described = target.describe(input);
        eprintln!(
            "PANIC in target {} (seed {}, iteration {iteration}): {message}\n  input ({} bytes): {}{}{}{}",
            name.name(),
            args.seed,
            input.len(),
            hex(&input[..input.len().min(256)]),
            if input.len() > 256 { "…" } else { "" },
            if described.is_empty() {
                String::new()
            } else {
                format!("\n  = {described}")
            },
            file.as_ref()
                .map(|p| format!("\n  written to {}", p.display()))
                .unwrap_or_default(),
        );
        self.crashes.push((
            sig,
            Crash {
                message,
                first_iteration: iteration,
                count: 1,
                input_hex: hex(&input[..input.len().min(256)]),
                input_len: input.len(),
                file,
            },
        ));
        Ok(())
    }
}

/// Writes a panicking input to `dir`, named so that it can be replayed.
fn write_crash_input(
    dir: &std::path::Path,
    name: TargetName,
    seed: u64,
    iteration: u64,
    input: &[u8],
) -> Result<PathBuf, FuzzError> {
    let path = dir.join(format!(
        "{}-seed{seed}-iteration{iteration}.bin",
        name.name()
    ));
    let io = |source| FuzzError::Io {
        path: path.clone(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    std::fs::write(&path, input).map_err(io)?;
    Ok(path)
}

fn expand(targets: &[TargetName]) -> Vec<TargetName> {
    let mut out = Vec::new();
    for t in targets {
        let add: &[TargetName] = match t {
            TargetName::All => &[
                TargetName::Wire,
                TargetName::Recording,
                TargetName::Capture,
                TargetName::Calibration,
            ],
            one => std::slice::from_ref(one),
        };
        for a in add {
            if !out.contains(a) {
                out.push(*a);
            }
        }
    }
    out
}

/// Runs one saved input through one target, panics left loud.
fn replay(args: &FuzzArgs, path: &std::path::Path) -> Result<FuzzReport, FuzzError> {
    let [name] = expand(&args.targets)[..] else {
        return Err(FuzzError::ReplayTarget);
    };
    if args.targets.contains(&TargetName::All) {
        return Err(FuzzError::ReplayTarget);
    }
    let input = std::fs::read(path).map_err(|source| FuzzError::Io {
        path: path.to_owned(),
        source,
    })?;
    let mut target: Box<dyn Target> = match name {
        TargetName::Calibration => {
            let mut t = targets::CalibrationTarget::new(1);
            t.always_reconstruct = true;
            Box::new(t)
        }
        other => make_target(other, args)?,
    };
    let described = target.describe(&input);
    if !described.is_empty() {
        println!("input: {described}");
    }
    let mut x = Exec::new(target.counters());
    let start = Instant::now();
    target.execute(&input, &mut x);
    println!(
        "replayed {} ({} bytes): no panic",
        path.display(),
        input.len()
    );
    let report = TargetReport {
        target: name.name().to_owned(),
        seed: 0,
        inputs: 1,
        accepted: u64::from(x.accepted),
        rejected: u64::from(!x.accepted),
        panics: 0,
        crashes: Vec::new(),
        corpus: 0,
        outcomes: 0,
        seconds: start.elapsed().as_secs_f64(),
        counters: target
            .counters()
            .iter()
            .zip(&x.counts)
            .map(|(n, v)| ((*n).to_owned(), *v))
            .collect(),
        note: String::new(),
        vm_hwm_mib: vm_hwm_mib(),
    };
    print_target(&report);
    Ok(FuzzReport {
        targets: vec![report],
        vm_hwm_mib: vm_hwm_mib(),
        max_rss_mib: args.max_rss_mib,
        within_memory_bound: true,
        panics: 0,
    })
}

/// Runs the campaign and prints its summary; the caller turns a report
/// that is not [`FuzzReport::ok`] into a failing exit.
pub fn run(args: &FuzzArgs) -> Result<FuzzReport, FuzzError> {
    let report = match &args.replay {
        Some(path) => replay(args, path)?,
        None => {
            if args.iterations == 0 {
                return Err(FuzzError::NoIterations);
            }
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(quiet_hook));
            let mut reports = Vec::new();
            let mut failure = None;
            for name in expand(&args.targets) {
                match fuzz_target(name, args) {
                    Ok(r) => {
                        print_target(&r);
                        reports.push(r);
                    }
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
            }
            std::panic::set_hook(previous);
            if let Some(e) = failure {
                return Err(e);
            }
            let hwm = vm_hwm_mib();
            let panics = reports.iter().map(|r| r.panics).sum();
            FuzzReport {
                targets: reports,
                vm_hwm_mib: hwm,
                max_rss_mib: args.max_rss_mib,
                within_memory_bound: hwm.is_none_or(|m| m <= args.max_rss_mib as f64),
                panics,
            }
        }
    };
    print_summary(&report);
    if let Some(path) = &args.summary_json {
        let text = serde_json::to_string_pretty(&report).expect("the report serialises");
        std::fs::write(path, text).map_err(|source| FuzzError::Io {
            path: path.clone(),
            source,
        })?;
    }
    Ok(report)
}

fn print_target(r: &TargetReport) {
    println!(
        "{}: {} inputs in {:.1} s, {} accepted, {} rejected, {} panics; corpus {}, outcomes {}",
        r.target, r.inputs, r.seconds, r.accepted, r.rejected, r.panics, r.corpus, r.outcomes
    );
    for (k, v) in &r.counters {
        println!("  {k:<36} {v:>12}");
    }
    if !r.note.is_empty() {
        println!("  ({})", r.note);
    }
    for c in &r.crashes {
        println!(
            "  PANIC ×{} first at iteration {}: {}",
            c.count, c.first_iteration, c.message
        );
    }
}

fn print_summary(report: &FuzzReport) {
    println!();
    println!(
        "{:<12} {:>10} {:>10} {:>10} {:>7} {:>8} {:>10}",
        "target", "inputs", "accepted", "rejected", "panics", "wall s", "VmHWM MiB"
    );
    for r in &report.targets {
        println!(
            "{:<12} {:>10} {:>10} {:>10} {:>7} {:>8.1} {:>10}",
            r.target,
            r.inputs,
            r.accepted,
            r.rejected,
            r.panics,
            r.seconds,
            r.vm_hwm_mib.map_or("n/a".to_owned(), |m| format!("{m:.1}"))
        );
    }
    println!(
        "memory high-water mark: {} (bound {} MiB): {}",
        report
            .vm_hwm_mib
            .map_or("n/a".to_owned(), |m| format!("{m:.1} MiB")),
        report.max_rss_mib,
        if report.within_memory_bound {
            "within"
        } else {
            "EXCEEDED"
        }
    );
    println!(
        "{}",
        if report.ok() {
            "fuzz: no panics".to_owned()
        } else {
            format!("fuzz: FAILED ({} panics)", report.panics)
        }
    );
}
