//! Mutations of concrete inputs, driven by the seeded PRNG: byte-level
//! damage (bit flips, interesting bytes, insertions, deletions, repeats,
//! cuts, splices of two inputs, injected delimiters), frame-aware damage
//! that re-frames a mutated payload with a correct CRC (so it reaches the
//! message decoder), and token-aware damage of JSON text.

use rand::Rng;
use rand::rngs::SmallRng;
use rhocap_shared::framing::{FrameDecoder, encode_frame};

const INTERESTING: [u8; 9] = [0x00, 0x01, 0x02, 0x7f, 0x80, 0xfe, 0xff, 0x40, 0x20];

/// Varints postcard reads as lengths and counts: lies of every size.
const LYING_VARINTS: [&[u8]; 5] = [
    &[0xff, 0xff, 0xff, 0xff, 0x0f],
    &[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01],
    &[
        0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80, 0x80,
    ],
    &[0xff, 0xff, 0x03],
    &[0x81, 0x01],
];

/// 1–4 byte-level mutations; `other` is a second input to splice from.
pub fn bytes(rng: &mut SmallRng, data: &mut Vec<u8>, other: &[u8]) {
    for _ in 0..rng.random_range(1..=4) {
        byte_op(rng, data, other);
    }
}

fn byte_op(rng: &mut SmallRng, data: &mut Vec<u8>, other: &[u8]) {
    if data.is_empty() {
        data.extend_from_slice(&other[..other.len().min(64)]);
        if data.is_empty() {
            data.push(rng.random());
        }
        return;
    }
    let len = data.len();
    let at = rng.random_range(0..len);
    match rng.random_range(0u8..12) {
        0 | 1 => data[at] ^= 1u8 << rng.random_range(0u32..8),
        2 => data[at] = INTERESTING[rng.random_range(0..INTERESTING.len())],
        3 => data[at] = rng.random(),
        4 => {
            let n = rng.random_range(1..=16);
            let fill: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            data.splice(at..at, fill);
        }
        5 => {
            let n = rng.random_range(1..=(len - at).min(64));
            data.drain(at..at + n);
        }
        6 => {
            // Repeat a range (a duplicated frame, a repeated field).
            let n = rng.random_range(1..=(len - at).min(512));
            let copy = data[at..at + n].to_vec();
            let to = rng.random_range(0..=len);
            data.splice(to..to, copy);
        }
        7 => data.truncate(at),
        8 => data.insert(at, 0),
        9 => {
            let lie = LYING_VARINTS[rng.random_range(0..LYING_VARINTS.len())];
            data.splice(at..at, lie.iter().copied());
        }
        10 if !other.is_empty() => {
            // Splice: this input's head, the other's tail.
            let from = rng.random_range(0..other.len());
            data.truncate(at);
            data.extend_from_slice(&other[from..]);
        }
        _ => {
            // Overwrite a run with one value (zeros, 0xff).
            let n = rng.random_range(1..=(len - at).min(32));
            let v = INTERESTING[rng.random_range(0..INTERESTING.len())];
            data[at..at + n].fill(v);
        }
    }
    // Keep inputs small: memory stays bounded, iterations cheap.
    data.truncate(1 << 16);
}

/// Decodes one frame of `stream[start..]`, damages its payload, and frames
/// it again with a correct CRC, in place. Returns false when no intact
/// frame was found (nothing changed).
pub fn frame_payload(rng: &mut SmallRng, stream: &mut Vec<u8>, start: usize) -> bool {
    if stream.len() <= start {
        return false;
    }
    // Frame boundaries: the delimiters after `start`.
    let mut bounds = vec![start];
    bounds.extend(
        stream[start..]
            .iter()
            .enumerate()
            .filter(|(_, b)| **b == 0)
            .map(|(i, _)| start + i + 1),
    );
    if bounds.len() < 2 {
        return false;
    }
    for _ in 0..4 {
        let k = rng.random_range(0..bounds.len() - 1);
        let (a, b) = (bounds[k], bounds[k + 1]);
        let mut payload = None;
        FrameDecoder::new(1 << 20).push(&stream[a..b], |f| {
            if let Ok(p) = f {
                payload = Some(p.to_vec());
            }
        });
        let Some(mut p) = payload else { continue };
        bytes(rng, &mut p, &[]);
        stream.splice(a..b, encode_frame(&p));
        return true;
    }
    false
}

/// Numbers and literals a JSON reader must survive.
const JSON_TOKENS: [&str; 18] = [
    "0",
    "-0",
    "1e-320",
    "5e-324",
    "1e999",
    "-1e999",
    "NaN",
    "Infinity",
    "null",
    "18446744073709551616",
    "4294967296",
    "-1",
    "0.5",
    "\"7\"",
    "[]",
    "{}",
    "true",
    "1.7976931348623157e308",
];

/// Strings a capture.json may hold in the wrong place: model names, the
/// format tag, and the fixture's files (good and bad).
const JSON_STRINGS: [&str; 14] = [
    "\"PINHOLE\"",
    "\"OPENCV\"",
    "\"OPENCV_FISHEYE\"",
    "\"rhocap-capture\"",
    "\"\"",
    "\"obs/4x3.exr\"",
    "\"obs/16x12.exr\"",
    "\"env/8x4.exr\"",
    "\"env/2x1.exr\"",
    "\"bad/nan.exr\"",
    "\"bad/cut.exr\"",
    "\"mesh/good.obj\"",
    "\"mesh/index.obj\"",
    "\"capture.json\"",
];

/// Token-aware mutation of JSON text, mostly keeping it JSON: a number or
/// a string replaced by a hostile one; now and then a structural character
/// dropped or doubled, a cut, or byte-level damage.
pub fn json_text(rng: &mut SmallRng, text: &mut Vec<u8>, other: &[u8]) {
    let ops = if rng.random_ratio(3, 4) { 1 } else { 2 };
    for _ in 0..ops {
        match rng.random_range(0u8..20) {
            0..=8 => {
                let numbers = token_spans(text, false);
                if numbers.is_empty() {
                    continue;
                }
                let (a, b) = numbers[rng.random_range(0..numbers.len())];
                let token = JSON_TOKENS[rng.random_range(0..JSON_TOKENS.len())];
                text.splice(a..b, token.bytes());
            }
            9..=14 => {
                let strings = token_spans(text, true);
                if strings.is_empty() {
                    continue;
                }
                let (a, b) = strings[rng.random_range(0..strings.len())];
                let token = JSON_STRINGS[rng.random_range(0..JSON_STRINGS.len())];
                text.splice(a..b, token.bytes());
            }
            15 | 16 => {
                let structural: Vec<usize> = text
                    .iter()
                    .enumerate()
                    .filter(|(_, c)| b"{}[],:\"".contains(c))
                    .map(|(i, _)| i)
                    .collect();
                if structural.is_empty() {
                    continue;
                }
                let i = structural[rng.random_range(0..structural.len())];
                if rng.random_bool(0.5) {
                    text.remove(i);
                } else {
                    let c = text[i];
                    text.insert(i, c);
                }
            }
            17 => {
                let at = rng.random_range(0..=text.len());
                text.truncate(at);
            }
            _ => bytes(rng, text, other),
        }
    }
}

/// Byte ranges of the numbers (or, with `strings`, the quoted strings,
/// quotes included) in JSON text.
fn token_spans(text: &[u8], strings: bool) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let c = text[i];
        if c == b'"' {
            let start = i;
            i += 1;
            while i < text.len() && text[i] != b'"' {
                i += if text[i] == b'\\' { 2 } else { 1 };
            }
            i = (i + 1).min(text.len());
            if strings {
                spans.push((start, i));
            }
            continue;
        }
        if c == b'-' || c.is_ascii_digit() {
            let start = i;
            while i < text.len()
                && matches!(text[i], b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E')
            {
                i += 1;
            }
            if !strings {
                spans.push((start, i));
            }
            continue;
        }
        i += 1;
    }
    spans
}
