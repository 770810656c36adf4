//! NRRD images with attached data (`.nrrd`), including 3D Slicer's
//! segmentations (`.seg.nrrd`: segment names and label values in
//! `SegmentN_*:=` key/value pairs, overlapping segments in layers along a
//! first `list` axis).
//!
//! Hand-written: no maintained Rust crate reads NRRD. The header is the text
//! format of teem's specification (NRRD0001–NRRD0005): `field: value`
//! lines and `key:=value` pairs up to a blank line, the voxels after it.

use super::{
    check_transform, checked_voxels, decode_labels, gz, LabelError, LabelFormat, LabelImage,
    Segment, VoxelType,
};
use nalgebra::{Matrix3, Vector3};
use std::collections::HashMap;

const FORMAT: &str = "NRRD";
/// The most bytes `byte skip` may skip (as NIfTI's extensions).
const MAX_SKIP_BYTES: i64 = 64 << 20;
/// A header longer than this is not an image's.
const MAX_HEADER_BYTES: usize = 1 << 20;

fn error(field: &str, message: impl Into<String>) -> LabelError {
    LabelError::Header {
        format: FORMAT,
        field: field.to_string(),
        message: message.into(),
    }
}

struct Header {
    fields: HashMap<String, String>,
    pairs: HashMap<String, String>,
    data_start: usize,
}

fn read_header(bytes: &[u8]) -> Result<Header, LabelError> {
    let window = &bytes[..bytes.len().min(MAX_HEADER_BYTES)];
    let mut fields = HashMap::new();
    let mut pairs = HashMap::new();
    let mut at = 0;
    let mut first = true;
    loop {
        let Some(end) = window[at..].iter().position(|&b| b == b'\n') else {
            return Err(if bytes.len() > MAX_HEADER_BYTES {
                error(
                    "header",
                    format!("no blank line ends it within {MAX_HEADER_BYTES} bytes"),
                )
            } else {
                LabelError::Truncated {
                    format: FORMAT,
                    what: "the header (no blank line before the data)",
                    needed: bytes.len() as u64 + 1,
                    got: bytes.len() as u64,
                }
            });
        };
        let raw = &window[at..at + end];
        at += end + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| error("header", format!("line ending at byte {at} is not text")))?
            .trim_end_matches('\r');
        if first {
            first = false;
            if !(line.starts_with("NRRD000") && line.len() == 8) {
                return Err(error(
                    "magic",
                    format!("{line:?} is not NRRD0001 … NRRD0005"),
                ));
            }
            continue;
        }
        if line.is_empty() {
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((key, value)) = line.split_once(":=") {
            pairs.insert(key.to_string(), value.to_string());
        } else if let Some((field, value)) = line.split_once(": ") {
            fields.insert(field.trim().to_ascii_lowercase(), value.trim().to_string());
        } else {
            return Err(error(
                "header",
                format!("line {line:?} is neither `field: value` nor `key:=value`"),
            ));
        }
    }
    Ok(Header {
        fields,
        pairs,
        data_start: at,
    })
}

fn voxel_type(name: &str) -> Result<VoxelType, LabelError> {
    Ok(match name.to_ascii_lowercase().as_str() {
        "signed char" | "int8" | "int8_t" => VoxelType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => VoxelType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            VoxelType::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
            VoxelType::U16
        }
        "int" | "signed int" | "int32" | "int32_t" => VoxelType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => VoxelType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => VoxelType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            VoxelType::U64
        }
        "float" => VoxelType::F32,
        "double" => VoxelType::F64,
        other => {
            return Err(LabelError::UnsupportedType {
                format: FORMAT,
                type_name: other.to_string(),
            })
        }
    })
}

/// `(a,b,c)` → the vector; `none` → None.
fn vector(field: &str, text: &str) -> Result<Option<Vector3<f64>>, LabelError> {
    let text = text.trim();
    if text == "none" {
        return Ok(None);
    }
    let inner = text
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| error(field, format!("{text:?} is not a vector (x,y,z)")))?;
    let parts: Vec<f64> = inner
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| error(field, format!("{text:?} is not a vector of numbers")))?;
    if parts.len() != 3 || parts.iter().any(|v| !v.is_finite()) {
        return Err(error(field, format!("{text:?} is not a finite 3-vector")));
    }
    Ok(Some(Vector3::new(parts[0], parts[1], parts[2])))
}

/// `(a,b,c) (d,e,f) none` → the items (vectors may hold no spaces).
fn vectors(field: &str, text: &str) -> Result<Vec<Option<Vector3<f64>>>, LabelError> {
    let mut items = Vec::new();
    let mut rest = text.trim();
    while !rest.is_empty() {
        let end = if rest.starts_with('(') {
            rest.find(')')
                .map(|e| e + 1)
                .ok_or_else(|| error(field, format!("{text:?}: a vector is not closed")))?
        } else {
            rest.find(char::is_whitespace).unwrap_or(rest.len())
        };
        items.push(vector(field, &rest[..end])?);
        rest = rest[end..].trim_start();
    }
    Ok(items)
}

/// The matrix from a NRRD `space` to RAS, and the name reported.
fn space_to_ras(space: Option<&str>) -> Result<(Matrix3<f64>, &'static str), LabelError> {
    let flip = |x: f64, y: f64| Matrix3::from_diagonal(&Vector3::new(x, y, 1.0));
    Ok(match space.map(str::to_ascii_lowercase).as_deref() {
        None => (Matrix3::identity(), "unstated (taken as RAS)"),
        Some("right-anterior-superior" | "ras") => (Matrix3::identity(), "RAS"),
        Some("left-posterior-superior" | "lps") => (flip(-1.0, -1.0), "LPS"),
        Some("left-anterior-superior" | "las") => (flip(-1.0, 1.0), "LAS"),
        Some("scanner-xyz" | "3d-right-handed") => (Matrix3::identity(), "scanner (taken as RAS)"),
        Some(other) => return Err(error("space", format!("{other:?}: use right-anterior-superior, left-posterior-superior or left-anterior-superior"))),
    })
}

fn units_to_mm(text: Option<&String>) -> Result<f64, LabelError> {
    let Some(text) = text else { return Ok(1.0) };
    let units: Vec<String> = text
        .split_whitespace()
        .map(|u| u.trim_matches('"').to_ascii_lowercase())
        .collect();
    let scale = |u: &str| match u {
        "mm" | "" => Some(1.0),
        "m" => Some(1000.0),
        "cm" => Some(10.0),
        "um" | "µm" | "micron" => Some(0.001),
        _ => None,
    };
    let first = units.first().map(String::as_str).unwrap_or("");
    match scale(first) {
        Some(s) if units.iter().all(|u| scale(u) == Some(s)) => Ok(s),
        _ => Err(error(
            "space units",
            format!("{text:?}: the three axes need one length unit (mm, cm, m or um)"),
        )),
    }
}

pub(super) fn parse(bytes: &[u8], max_voxels: u64) -> Result<LabelImage, LabelError> {
    let header = read_header(bytes)?;
    let get = |f: &str| header.fields.get(f);
    if get("data file").or(get("datafile")).is_some() {
        return Err(error("data file", "the voxels are in a detached file; save the image with attached data (.nrrd, .seg.nrrd)"));
    }
    let kind = voxel_type(get("type").ok_or_else(|| error("type", "missing"))?)?;
    let dimension: usize = get("dimension")
        .ok_or_else(|| error("dimension", "missing"))?
        .parse()
        .map_err(|_| error("dimension", "not a whole number"))?;
    if !(dimension == 3 || dimension == 4) {
        return Err(error(
            "dimension",
            format!("{dimension}; a label image has 3 (or 4 for a layered segmentation)"),
        ));
    }
    let sizes: Vec<u64> = get("sizes")
        .ok_or_else(|| error("sizes", "missing"))?
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| error("sizes", "not whole numbers"))?;
    if sizes.len() != dimension || sizes.contains(&0) {
        return Err(error(
            "sizes",
            format!("{sizes:?}: {dimension} positive sizes expected"),
        ));
    }
    checked_voxels(&sizes, max_voxels)?;
    let kinds: Vec<String> = get("kinds")
        .map(|k| k.split_whitespace().map(str::to_ascii_lowercase).collect())
        .unwrap_or_default();
    // The first axis of a 4-D image is the layers (Slicer's `list` axis).
    let spatial_from = dimension - 3;
    if dimension == 4 && kinds.first().is_some_and(|k| k == "domain" || k == "space") {
        return Err(error(
            "kinds",
            "a 4-D image's first axis must be its layers (list); the others domain",
        ));
    }
    let layers = if dimension == 4 { sizes[0] as usize } else { 1 };
    let dims = [0, 1, 2].map(|n| sizes[spatial_from + n] as usize);

    let (to_ras, source_space) = space_to_ras(get("space").map(String::as_str))?;
    let to_mm = units_to_mm(get("space units"))?;
    let (columns, origin, transform_source) = if let Some(text) = get("space directions") {
        let items = vectors("space directions", text)?;
        if items.len() != dimension {
            return Err(error(
                "space directions",
                format!("{} entries for {dimension} axes", items.len()),
            ));
        }
        if dimension == 4 && items[0].is_some() {
            return Err(error(
                "space directions",
                "the layer axis has a direction; it must be none",
            ));
        }
        let spatial: Vec<Vector3<f64>> = items[spatial_from..]
            .iter()
            .map(|v| v.ok_or_else(|| error("space directions", "a spatial axis is `none`")))
            .collect::<Result<_, _>>()?;
        let origin = match get("space origin") {
            Some(o) => vector("space origin", o)?.ok_or_else(|| error("space origin", "none"))?,
            None => Vector3::zeros(),
        };
        (Matrix3::from_columns(&spatial), origin, "space directions")
    } else if let Some(text) = get("spacings") {
        let spacings: Vec<f64> = text
            .split_whitespace()
            .filter(|s| !s.eq_ignore_ascii_case("nan"))
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|_| error("spacings", "not numbers"))?;
        if spacings.len() != 3 {
            return Err(error(
                "spacings",
                format!("{} spatial spacings, 3 expected", spacings.len()),
            ));
        }
        (
            Matrix3::from_diagonal(&Vector3::new(spacings[0], spacings[1], spacings[2])),
            Vector3::zeros(),
            "spacings",
        )
    } else {
        (Matrix3::identity(), Vector3::zeros(), "none (unit voxels)")
    };
    let linear = to_ras * columns * to_mm;
    let offset = to_ras * origin * to_mm;
    check_transform(FORMAT, transform_source, &linear)?;

    let big_endian = match get("endian").map(|e| e.to_ascii_lowercase()) {
        None => false,
        Some(e) if e == "little" => false,
        Some(e) if e == "big" => true,
        Some(e) => return Err(error("endian", format!("{e:?} is neither little nor big"))),
    };
    let needed = sizes.iter().product::<u64>() * kind.bytes() as u64;
    let byte_skip: i64 = match get("byte skip").or(get("byteskip")) {
        Some(s) => s
            .parse()
            .map_err(|_| error("byte skip", "not a whole number"))?,
        None => 0,
    };
    if !(-1..=MAX_SKIP_BYTES).contains(&byte_skip) {
        return Err(error(
            "byte skip",
            format!("{byte_skip}; -1 or a count of bytes up to {MAX_SKIP_BYTES}"),
        ));
    }
    if let Some(lines) = get("line skip").or(get("lineskip")) {
        if lines.trim() != "0" {
            return Err(error(
                "line skip",
                format!("{lines}: lines before the data are not read; save without them"),
            ));
        }
    }
    let payload = &bytes[header.data_start..];
    let encoding = get("encoding")
        .ok_or_else(|| error("encoding", "missing"))?
        .to_ascii_lowercase();
    let data: std::borrow::Cow<[u8]> = match encoding.as_str() {
        "raw" => {
            let start = if byte_skip == -1 {
                payload.len().saturating_sub(needed as usize)
            } else {
                byte_skip as usize
            };
            let available = payload.len().saturating_sub(start) as u64;
            if available < needed {
                return Err(LabelError::Truncated {
                    format: FORMAT,
                    what: "the voxels",
                    needed,
                    got: available,
                });
            }
            std::borrow::Cow::Borrowed(&payload[start..start + needed as usize])
        }
        "gzip" | "gz" => {
            if byte_skip == -1 {
                return Err(error("byte skip", "-1 is only meaningful for raw data"));
            }
            // The skipped bytes are inflated and dropped, never kept.
            let mut decoder = flate2::read::MultiGzDecoder::new(payload);
            let skip = byte_skip as u64;
            let skipped = std::io::copy(
                &mut std::io::Read::take(&mut decoder, skip),
                &mut std::io::sink(),
            )
            .map_err(|e| LabelError::Decompress {
                format: FORMAT,
                message: e.to_string(),
            })?;
            if skipped < skip {
                return Err(LabelError::Truncated {
                    format: FORMAT,
                    what: "the skipped bytes",
                    needed: skip,
                    got: skipped,
                });
            }
            std::borrow::Cow::Owned(gz::read_exactly(
                &mut decoder,
                needed,
                FORMAT,
                "the voxels",
            )?)
        }
        "ascii" | "text" | "txt" => {
            if byte_skip != 0 {
                return Err(error(
                    "byte skip",
                    "ascii data is read from the blank line on; save without a byte skip",
                ));
            }
            std::borrow::Cow::Owned(ascii_to_f64_bytes(payload, needed / kind.bytes() as u64)?)
        }
        other => {
            return Err(error(
                "encoding",
                format!("{other:?}: use raw, gzip or ascii"),
            ))
        }
    };
    let (kind, big_endian) = if matches!(encoding.as_str(), "ascii" | "text" | "txt") {
        (VoxelType::F64, false)
    } else {
        (kind, big_endian)
    };

    let voxels = dims[0] * dims[1] * dims[2];
    let layer_values: Vec<Vec<i32>> = if layers == 1 {
        vec![decode_labels(&data, kind, big_endian, None, dims)?]
    } else {
        // Interleaved: the layer index runs fastest.
        let all = decode_labels(
            &data,
            kind,
            big_endian,
            None,
            [layers * dims[0], dims[1], dims[2]],
        )?;
        (0..layers)
            .map(|l| (0..voxels).map(|v| all[v * layers + l]).collect())
            .collect()
    };
    Ok(LabelImage {
        format: LabelFormat::Nrrd,
        dims,
        layers: layer_values,
        linear,
        offset,
        transform_source,
        source_space,
        segments: segments(&header.pairs, layers)?,
    })
}

/// 3D Slicer's `SegmentN_Name`, `SegmentN_LabelValue` and `SegmentN_Layer`;
/// files from before Slicer 4.11 have one layer per segment and value 1.
fn segments(pairs: &HashMap<String, String>, layers: usize) -> Result<Vec<Segment>, LabelError> {
    let layered = layers > 1;
    let mut out = Vec::new();
    for n in 0.. {
        let Some(name) = pairs.get(&format!("Segment{n}_Name")) else {
            break;
        };
        let number = |key: &str, default: i64| -> Result<i64, LabelError> {
            match pairs.get(&format!("Segment{n}_{key}")) {
                Some(v) => v.trim().parse().map_err(|_| {
                    error(
                        &format!("Segment{n}_{key}"),
                        format!("{v:?} is not a whole number"),
                    )
                }),
                None => Ok(default),
            }
        };
        let layer = number("Layer", if layered { n } else { 0 })?;
        let label_value = number("LabelValue", if layered { 1 } else { n + 1 })?;
        if !(0..layers as i64).contains(&layer) {
            return Err(error(
                &format!("Segment{n}_Layer"),
                format!("{layer}, but the image has {layers} layer(s)"),
            ));
        }
        if label_value < i32::MIN as i64 || label_value > i32::MAX as i64 {
            return Err(error(
                &format!("Segment{n}_LabelValue"),
                format!("{label_value} is beyond a 32-bit label"),
            ));
        }
        out.push(Segment {
            name: name.clone(),
            layer: layer as usize,
            label_value: label_value as i32,
        });
    }
    Ok(out)
}

/// ASCII data: whitespace-separated numbers, re-encoded as little-endian f64.
fn ascii_to_f64_bytes(payload: &[u8], count: u64) -> Result<Vec<u8>, LabelError> {
    let text = std::str::from_utf8(payload)
        .map_err(|_| error("encoding", "ascii data that is not text"))?;
    let mut out = Vec::new();
    let mut got = 0u64;
    for token in text.split_whitespace().take(count as usize) {
        let v: f64 = token
            .parse()
            .map_err(|_| error("encoding", format!("ascii value {token:?} is not a number")))?;
        out.extend_from_slice(&v.to_le_bytes());
        got += 1;
    }
    if got < count {
        return Err(LabelError::Truncated {
            format: FORMAT,
            what: "the ascii voxels",
            needed: count,
            got,
        });
    }
    Ok(out)
}
