//! Volume mesh formats: VTU (VTK XML), legacy VTK, Gmsh MSH, Abaqus INP, FEBio FEB.
//!
//! Writers export the cell tags (region, roi_id, on_boundary) and the boundary node
//! set in each format's own way; readers restore them when present and
//! otherwise recompute the boundary with [`VolumeMesh::mark_boundary`]. Every
//! reader returns typed errors with a line or byte offset, never panics, never
//! allocates on the word of a header alone, and checks the topology
//! ([`VolumeMesh::check_topology`]) before returning.

mod feb;
mod inp;
mod legacy;
mod msh;
pub mod preview;
pub mod samples;
mod text;
mod vtu;

use crate::mesh::{Cell, CellKind, CellTags, Region, TopologyError, VolumeMesh};
use std::io::Write;
use std::path::Path;

pub use msh::write_msh22;
pub use vtu::{write_vtu_with, VtuEncoding};

/// The volume mesh formats we read and write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VolumeFormat {
    /// VTK XML unstructured grid (`.vtu`).
    Vtu,
    /// Legacy VTK (`.vtk`).
    Vtk,
    /// Gmsh MSH (`.msh`): 4.1 written, 4.1 and 2.2 read.
    Msh,
    /// Abaqus input deck (`.inp`).
    Inp,
    /// FEBio 4.0 input deck (`.feb`).
    Feb,
}

impl VolumeFormat {
    pub const ALL: [VolumeFormat; 5] = [
        VolumeFormat::Vtu,
        VolumeFormat::Vtk,
        VolumeFormat::Msh,
        VolumeFormat::Inp,
        VolumeFormat::Feb,
    ];

    /// The format of a file extension, with or without its dot, in any case.
    pub fn from_extension(ext: &str) -> Option<VolumeFormat> {
        match ext
            .trim()
            .trim_start_matches('.')
            .to_ascii_lowercase()
            .as_str()
        {
            "vtu" => Some(VolumeFormat::Vtu),
            "vtk" => Some(VolumeFormat::Vtk),
            "msh" => Some(VolumeFormat::Msh),
            "inp" => Some(VolumeFormat::Inp),
            "feb" => Some(VolumeFormat::Feb),
            _ => None,
        }
    }

    pub fn from_path(path: &Path) -> Option<VolumeFormat> {
        path.extension()
            .and_then(|e| e.to_str())
            .and_then(VolumeFormat::from_extension)
    }

    /// The lowercase name, also the file extension.
    pub const fn name(self) -> &'static str {
        match self {
            VolumeFormat::Vtu => "vtu",
            VolumeFormat::Vtk => "vtk",
            VolumeFormat::Msh => "msh",
            VolumeFormat::Inp => "inp",
            VolumeFormat::Feb => "feb",
        }
    }

    /// The media type served and matched against `Accept` (vendor types:
    /// none of these formats has a registered one).
    pub const fn media_type(self) -> &'static str {
        match self {
            VolumeFormat::Vtu => "application/vnd.vtk.vtu+xml",
            VolumeFormat::Vtk => "application/vnd.vtk.legacy",
            VolumeFormat::Msh => "application/vnd.gmsh.msh",
            VolumeFormat::Inp => "application/vnd.abaqus.inp",
            VolumeFormat::Feb => "application/vnd.febio.feb+xml",
        }
    }

    pub fn from_media_type(media_type: &str) -> Option<VolumeFormat> {
        let media_type = media_type.trim().to_ascii_lowercase();
        VolumeFormat::ALL
            .into_iter()
            .find(|f| f.media_type() == media_type)
    }

    pub const fn extension(self) -> &'static str {
        self.name()
    }

    /// Guesses the format from the first bytes of a file.
    pub fn sniff(bytes: &[u8]) -> Option<VolumeFormat> {
        let head = &bytes[..bytes.len().min(4096)];
        let start = head
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .unwrap_or(head.len());
        let head = &head[start..];
        if head.starts_with(b"# vtk DataFile") {
            Some(VolumeFormat::Vtk)
        } else if head.starts_with(b"$MeshFormat") {
            Some(VolumeFormat::Msh)
        } else if head.starts_with(b"<") && contains(head, b"<febio_spec") {
            Some(VolumeFormat::Feb)
        } else if head.starts_with(b"<") && contains(head, b"<VTKFile") {
            Some(VolumeFormat::Vtu)
        } else if head.starts_with(b"*") || head.starts_with(b"**") {
            Some(VolumeFormat::Inp)
        } else {
            None
        }
    }
}

impl std::fmt::Display for VolumeFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            VolumeFormat::Vtu => "VTU",
            VolumeFormat::Vtk => "legacy VTK",
            VolumeFormat::Msh => "Gmsh MSH",
            VolumeFormat::Inp => "Abaqus INP",
            VolumeFormat::Feb => "FEBio FEB",
        })
    }
}

pub(crate) fn contains(hay: &[u8], needle: &[u8]) -> bool {
    find(hay, needle).is_some()
}

pub(crate) fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || hay.len() < needle.len() {
        return None;
    }
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Why a volume mesh file was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MeshReadError {
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },

    #[error("cannot tell the format of {path}: use the extension .vtu, .vtk, .msh, .inp or .feb")]
    UnknownFormat { path: String },

    #[error("{format} error at {at}: {message}")]
    Syntax {
        format: VolumeFormat,
        /// "line N" or "byte N".
        at: String,
        message: String,
    },

    #[error("{format}: cell {cell} (at {at}) is a {type_name}, a 3D cell type roimesh does not support (only linear tetrahedra, pyramids, prisms, hexahedra)")]
    UnsupportedCell {
        format: VolumeFormat,
        at: String,
        cell: usize,
        type_name: String,
    },

    #[error("{format}: {source}")]
    Topology {
        format: VolumeFormat,
        source: TopologyError,
    },
}

/// The per-cell quality fields every writer that can carry them exports
/// (ParaView colours by them): Verdict's scaled Jacobian, the Jacobian ratio
/// (3.2.1), the ARC (3.3.6) and validity (every corner det J > 0), computed
/// by [`crate::quality::evaluate_cells`]. A non-finite value (a degenerate
/// cell's ratio) is written as ±`f64::MAX`: text readers (VTK's legacy one)
/// cannot parse `inf`.
pub(crate) struct CellFields {
    pub scaled_jacobian: Vec<f64>,
    pub jacobian_ratio: Vec<f64>,
    pub aspect_ratio: Vec<f64>,
    pub valid: Vec<u8>,
}

impl CellFields {
    pub(crate) fn of(mesh: &VolumeMesh) -> CellFields {
        let finite = |x: f64| {
            if x.is_finite() {
                x
            } else if x.is_nan() {
                -f64::MAX
            } else {
                f64::MAX.copysign(x)
            }
        };
        use rayon::prelude::*;
        // A writer is handed any mesh, even one whose nodes are out of
        // range (the readers' own tests write such): those cells are not
        // measured (NaN, written as -MAX, invalid) instead of panicking.
        let cells: Vec<crate::quality::CellQuality> = mesh
            .cells
            .par_iter()
            .map(|cell| {
                if cell
                    .nodes()
                    .iter()
                    .all(|&n| (n as usize) < mesh.points.len())
                {
                    let corners = mesh.cell_points(cell);
                    crate::quality::evaluate_cell(
                        cell.kind,
                        corners.points(),
                        crate::quality::DEFAULT_POOR_THRESHOLD,
                    )
                } else {
                    crate::quality::CellQuality {
                        kind: cell.kind,
                        volume: f64::NAN,
                        min_det_j: f64::NAN,
                        jacobian_ratio: f64::NAN,
                        scaled_jacobian: f64::NAN,
                        aspect_ratio: f64::NAN,
                        worst_warping_factor: f64::NAN,
                        class: crate::quality::CellClass::Invalid,
                    }
                }
            })
            .collect();
        CellFields {
            scaled_jacobian: cells.iter().map(|q| finite(q.scaled_jacobian)).collect(),
            jacobian_ratio: cells.iter().map(|q| finite(q.jacobian_ratio)).collect(),
            aspect_ratio: cells.iter().map(|q| finite(q.aspect_ratio)).collect(),
            valid: cells
                .iter()
                .map(|q| (q.class != crate::quality::CellClass::Invalid) as u8)
                .collect(),
        }
    }

    /// The real-valued fields by name, in the order they are written.
    pub(crate) fn reals(&self) -> [(&'static str, &[f64]); 3] {
        [
            ("scaled_jacobian", &self.scaled_jacobian),
            ("jacobian_ratio", &self.jacobian_ratio),
            ("aspect_ratio", &self.aspect_ratio),
        ]
    }
}

/// The roimesh release that writes the files, named in each.
pub const ROIMESH_VERSION: &str = env!("CARGO_PKG_VERSION");

/// What a written mesh says about itself besides its cells and tags: every
/// writer puts the units and the provenance (roimesh version, job id when
/// there is one) in its header, and VTU, legacy VTK and MSH the
/// displacement, where given, as a point vector.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Annotations {
    /// The length unit of the coordinates (see [`check_units`]); `None` is
    /// written as `unknown`: the input's, whatever it was.
    pub units: Option<String>,
    /// The service job that made the mesh.
    pub job_id: Option<String>,
    /// Per node, its position in this mesh minus its position in the mesh
    /// it came from (a repair's input); one entry per node.
    pub displacement: Option<Vec<nalgebra::Vector3<f64>>>,
}

impl Annotations {
    /// The units as written: the given ones or `unknown`.
    pub fn units_or_unknown(&self) -> &str {
        self.units.as_deref().unwrap_or("unknown")
    }

    /// The units and job id as a header may hold them: the fields are
    /// public, so a caller may have skipped [`check_units`]; anything but
    /// printable ASCII (a line break would end a legacy VTK title or start
    /// an INP keyword) becomes `_`.
    fn printable(text: &str) -> String {
        text.chars()
            .map(|c| if c.is_ascii_graphic() { c } else { '_' })
            .collect()
    }

    /// The displacement when it has one entry per node of `mesh` (a writer
    /// handed a mismatched one leaves it out rather than write a broken file).
    pub(crate) fn displacement_of(&self, mesh: &VolumeMesh) -> Option<&[nalgebra::Vector3<f64>]> {
        self.displacement
            .as_deref()
            .filter(|d| d.len() == mesh.points.len())
    }

    /// `key value` pairs of the provenance, in the order written.
    pub(crate) fn provenance(&self) -> Vec<(&'static str, String)> {
        let mut pairs = vec![
            ("roimesh_version", ROIMESH_VERSION.to_string()),
            ("units", Self::printable(self.units_or_unknown())),
        ];
        if let Some(job) = &self.job_id {
            pairs.push(("job_id", Self::printable(job)));
        }
        pairs
    }

    /// The provenance as a JSON object, for reports.
    pub fn provenance_json(&self) -> serde_json::Value {
        serde_json::Value::Object(
            self.provenance()
                .into_iter()
                .map(|(k, v)| (k.to_string(), serde_json::Value::String(v.to_string())))
                .collect(),
        )
    }

    /// One line for headers: `roimesh 0.1.0 volume mesh, units mm, job <id>`.
    pub(crate) fn title(&self) -> String {
        let mut title = format!(
            "roimesh {ROIMESH_VERSION} volume mesh, units {}",
            Self::printable(self.units_or_unknown())
        );
        if let Some(job) = &self.job_id {
            title.push_str(", job ");
            title.push_str(&Self::printable(job));
        }
        title
    }

    /// [`Annotations::title`] as the text of an XML comment, which may not
    /// hold `--`: a space goes between two dashes.
    pub(crate) fn comment(&self) -> String {
        let mut text = String::new();
        for c in self.title().chars() {
            if c == '-' && text.ends_with('-') {
                text.push(' ');
            }
            text.push(c);
        }
        text
    }
}

/// Why a `units` value was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("units must be 1 to 32 ASCII letters, digits and . / _ - ^, no two dashes together (for example mm, m, cm, um), got {0:?}")]
pub struct InvalidUnits(pub String);

/// Checks a `units` value: short, and made of characters every format can
/// carry as they are (ASCII: Abaqus' heading and FEBio's ISO-8859-1 decks;
/// no quote, markup, space or line break; no `--`, which ends an XML comment).
pub fn check_units(units: &str) -> Result<(), InvalidUnits> {
    let ok = (1..=32).contains(&units.chars().count())
        && !units.contains("--")
        && units
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '/' | '_' | '-' | '^'));
    if ok {
        Ok(())
    } else {
        Err(InvalidUnits(units.chars().take(40).collect()))
    }
}

/// Writes a mesh in a format, with no units or provenance but the version.
pub fn write_volume(
    mesh: &VolumeMesh,
    format: VolumeFormat,
    out: &mut impl Write,
) -> std::io::Result<()> {
    write_volume_annotated(mesh, format, &Annotations::default(), out)
}

/// Writes a mesh in a format with its [`Annotations`].
pub fn write_volume_annotated(
    mesh: &VolumeMesh,
    format: VolumeFormat,
    notes: &Annotations,
    out: &mut impl Write,
) -> std::io::Result<()> {
    VolumeWriter::new(mesh, notes).write(format, out)
}

/// A mesh and its annotations to be written in several formats: the
/// per-cell quality fields that VTU, VTK and MSH carry are evaluated once,
/// by the first of them written, not once per format.
pub struct VolumeWriter<'a> {
    mesh: &'a VolumeMesh,
    notes: &'a Annotations,
    fields: std::sync::OnceLock<CellFields>,
}

impl<'a> VolumeWriter<'a> {
    pub fn new(mesh: &'a VolumeMesh, notes: &'a Annotations) -> VolumeWriter<'a> {
        VolumeWriter {
            mesh,
            notes,
            fields: std::sync::OnceLock::new(),
        }
    }

    /// Writes the mesh in `format`, buffered.
    pub fn write(&self, format: VolumeFormat, out: &mut impl Write) -> std::io::Result<()> {
        let (mesh, notes) = (self.mesh, self.notes);
        let fields = || self.fields.get_or_init(|| CellFields::of(mesh));
        let mut buffered = std::io::BufWriter::with_capacity(1 << 16, out);
        match format {
            VolumeFormat::Vtu => vtu::write(
                mesh,
                VtuEncoding::AppendedRaw,
                notes,
                fields(),
                &mut buffered,
            )?,
            VolumeFormat::Vtk => legacy::write(mesh, notes, fields(), &mut buffered)?,
            VolumeFormat::Msh => msh::write(mesh, notes, fields(), &mut buffered)?,
            VolumeFormat::Inp => inp::write(mesh, notes, &mut buffered)?,
            VolumeFormat::Feb => feb::write(mesh, notes, &mut buffered)?,
        }
        buffered.flush()
    }
}

/// Writes a mesh to `path` (format from its extension) atomically: into a
/// temporary file in the same directory, synced, then renamed over `path`, so
/// a reader never sees half a file and a crash leaves the old one intact.
pub fn write_volume_file(
    mesh: &VolumeMesh,
    notes: &Annotations,
    path: &Path,
) -> std::io::Result<()> {
    let format = VolumeFormat::from_path(path).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "{}: unknown volume mesh extension (use .vtu, .vtk, .msh, .inp or .feb)",
                path.display()
            ),
        )
    })?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(
        ".{name}.{}.{}.tmp",
        std::process::id(),
        TMP_COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        write_volume_annotated(mesh, format, notes, &mut file)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)?;
        // The rename is durable once the directory entry is synced.
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

static TMP_COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Reads a mesh held in memory.
pub fn read_volume(bytes: &[u8], format: VolumeFormat) -> Result<VolumeMesh, MeshReadError> {
    match format {
        VolumeFormat::Vtu => vtu::read(bytes),
        VolumeFormat::Vtk => legacy::read(bytes),
        VolumeFormat::Msh => msh::read(bytes),
        VolumeFormat::Inp => inp::read(bytes),
        VolumeFormat::Feb => feb::read(bytes),
    }
}

/// Reads a mesh file; the format comes from the extension or, failing that, the content.
pub fn read_volume_file(path: &Path) -> Result<VolumeMesh, MeshReadError> {
    let bytes = std::fs::read(path).map_err(|e| MeshReadError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let format = VolumeFormat::from_path(path)
        .or_else(|| VolumeFormat::sniff(&bytes))
        .ok_or_else(|| MeshReadError::UnknownFormat {
            path: path.display().to_string(),
        })?;
    read_volume(&bytes, format)
}

/// The per-cell and per-node data a file may carry besides the cells.
#[derive(Default)]
pub(crate) struct Tags {
    pub region: Option<Vec<Region>>,
    /// Per-RoI ids (0 rest, k the k-th RoI); when present they decide the
    /// region too.
    pub roi_id: Option<Vec<u8>>,
    pub on_boundary: Option<Vec<bool>>,
    pub boundary_nodes: Option<Vec<bool>>,
}

/// The names a solver deck gives the sets roimesh writes (INP's `*ELSET`
/// and `*NSET`, FEBio's `ElementSet` and `NodeSet`).
pub(crate) struct SetNames {
    /// The element set of every RoI cell.
    pub roi: &'static str,
    /// The element set of every cell outside the RoIs.
    pub rest: &'static str,
    /// RoI k's element set is this prefix and k.
    pub roi_prefix: &'static str,
    pub on_boundary: &'static str,
    /// The node set of the boundary.
    pub boundary: &'static str,
}

/// The element sets a deck carries for the regions, in this order: every
/// RoI cell, the rest, the cells on the boundary, then one per RoI id; each
/// as 1-based cell ids (the decks number elements from 1 in cell order).
pub(crate) fn region_sets(mesh: &VolumeMesh, names: &SetNames) -> Vec<(String, Vec<usize>)> {
    let members = |f: &dyn Fn(&Cell) -> bool| cell_ids(mesh, f);
    let mut sets: Vec<(String, Vec<usize>)> = vec![
        (names.roi.into(), members(&|c| c.tags.region == Region::Roi)),
        (
            names.rest.into(),
            members(&|c| c.tags.region == Region::Rest),
        ),
        (names.on_boundary.into(), members(&|c| c.tags.on_boundary)),
    ];
    for k in mesh.roi_ids() {
        sets.push((
            format!("{}{k}", names.roi_prefix),
            members(&|c| c.tags.roi_id == k),
        ));
    }
    sets
}

/// The 1-based ids (cell index + 1, as the decks number elements) of the
/// cells that pass `f`.
pub(crate) fn cell_ids(mesh: &VolumeMesh, f: &dyn Fn(&Cell) -> bool) -> Vec<usize> {
    (0..mesh.cells.len())
        .filter(|&i| f(&mesh.cells[i]))
        .map(|i| i + 1)
        .collect()
}

/// The tags named sets give to `cells` cells and `nodes` nodes:
/// `element_position` maps an element id to its cell index, `node_index` a
/// node id to its index; ids a set names but the
/// deck does not define are ignored. Each RoI's set `<prefix>k` gives the
/// RoI id (a cell in several keeps the first); the boundary is taken only
/// when both its element and node sets are there.
pub(crate) fn tags_from_sets(
    names: &SetNames,
    element_sets: &std::collections::HashMap<String, Vec<u64>>,
    node_sets: &std::collections::HashMap<String, Vec<u64>>,
    element_position: &std::collections::HashMap<u64, usize>,
    node_index: &std::collections::HashMap<u64, u32>,
    cells: usize,
    nodes: usize,
) -> Tags {
    let flags = |set: Option<&Vec<u64>>| {
        set.map(|ids| {
            let mut f = vec![false; cells];
            for id in ids {
                if let Some(&p) = element_position.get(id) {
                    f[p] = true;
                }
            }
            f
        })
    };
    let region = flags(element_sets.get(names.roi)).map(|f| {
        f.into_iter()
            .map(|r| if r { Region::Roi } else { Region::Rest })
            .collect()
    });
    let mut roi_sets: Vec<(u8, &Vec<u64>)> = element_sets
        .iter()
        .filter_map(|(name, ids)| {
            let k: u8 = name.strip_prefix(names.roi_prefix)?.parse().ok()?;
            (k > 0).then_some((k, ids))
        })
        .collect();
    // Highest first, so that the lowest RoI a cell is in is written last.
    roi_sets.sort_unstable_by_key(|&(k, _)| std::cmp::Reverse(k));
    let roi_id = (!roi_sets.is_empty()).then(|| {
        let mut id = vec![0u8; cells];
        for (k, ids) in roi_sets {
            for e in ids {
                if let Some(&p) = element_position.get(e) {
                    id[p] = k;
                }
            }
        }
        id
    });
    let on_boundary = flags(element_sets.get(names.on_boundary));
    let boundary = node_sets.get(names.boundary).map(|ids| {
        let mut mask = vec![false; nodes];
        for id in ids {
            if let Some(&i) = node_index.get(id) {
                mask[i as usize] = true;
            }
        }
        mask
    });
    let (on_boundary, boundary_nodes) = match (on_boundary, boundary) {
        (Some(a), Some(b)) => (Some(a), Some(b)),
        _ => (None, None),
    };
    Tags {
        region,
        roi_id,
        on_boundary,
        boundary_nodes,
    }
}

/// The value of an XML attribute.
pub(crate) fn xml_attr(e: &quick_xml::events::BytesStart, key: &str) -> Option<String> {
    e.attributes()
        .flatten()
        .find(|a| a.key.as_ref() == key)
        .map(|a| a.value.to_string())
}

/// Assembles what a reader decoded: checks the topology first (so that no
/// later step indexes out of range), then applies the tags or recomputes the
/// boundary when the file did not carry it.
pub(crate) fn assemble(
    format: VolumeFormat,
    points: Vec<crate::mesh::Point>,
    cells: Vec<Cell>,
    tags: Tags,
) -> Result<VolumeMesh, MeshReadError> {
    let mut mesh = VolumeMesh::new(points, cells);
    mesh.check_topology()
        .map_err(|source| MeshReadError::Topology { format, source })?;
    let n = mesh.cells.len();
    let syntax = |what: &str, len: usize, want: usize| MeshReadError::Syntax {
        format,
        at: "cell/point data".into(),
        message: format!("the {what} array has {len} values for {want} entries"),
    };
    if let Some(region) = &tags.region {
        if region.len() != n {
            return Err(syntax("region", region.len(), n));
        }
        for (c, r) in mesh.cells.iter_mut().zip(region) {
            c.tags.region = *r;
            // A file that tells RoI from rest but not which RoI has one.
            c.tags.roi_id = u8::from(*r == Region::Roi);
        }
    }
    if let Some(ids) = &tags.roi_id {
        if ids.len() != n {
            return Err(syntax("roi_id", ids.len(), n));
        }
        // A file edited by hand (a region repainted in ParaView, a cell moved
        // between sets) may tell two stories: refuse it rather than pick one.
        if let Some(region) = &tags.region {
            if let Some(cell) = (0..n).find(|&c| (region[c] == Region::Roi) != (ids[c] != 0)) {
                return Err(MeshReadError::Syntax {
                    format,
                    at: "cell/point data".into(),
                    message: format!(
                        "cell {cell}: its region is {} but its roi_id is {}; make them agree (roi_id 0 is the rest)",
                        if region[cell] == Region::Roi { "roi" } else { "rest" },
                        ids[cell]
                    ),
                });
            }
        }
        for (c, &id) in mesh.cells.iter_mut().zip(ids) {
            let on_boundary = c.tags.on_boundary;
            c.tags = CellTags {
                on_boundary,
                ..CellTags::in_roi(id)
            };
        }
    }
    match (&tags.on_boundary, &tags.boundary_nodes) {
        (Some(on), Some(nodes)) => {
            if on.len() != n {
                return Err(syntax("on_boundary", on.len(), n));
            }
            if nodes.len() != mesh.points.len() {
                return Err(syntax("boundary", nodes.len(), mesh.points.len()));
            }
            for (c, &b) in mesh.cells.iter_mut().zip(on) {
                c.tags.on_boundary = b;
            }
            mesh.boundary_nodes = (0..nodes.len() as u32)
                .filter(|&i| nodes[i as usize])
                .collect();
        }
        _ => mesh.mark_boundary(),
    }
    Ok(mesh)
}

/// A `roi_id` value read from a file: an integer in 0..=255.
pub(crate) fn roi_id_of(value: f64) -> Option<u8> {
    (value.fract() == 0.0 && (0.0..=255.0).contains(&value)).then_some(value as u8)
}

/// What a 0/1 tag value means as a region.
pub(crate) fn region_of(value: f64) -> Region {
    if value != 0.0 {
        Region::Roi
    } else {
        Region::Rest
    }
}

/// VTK cell types: Some(dimension) for every type VTK defines (vtkCellType.h),
/// so readers can skip lower-dimensional cells and refuse unsupported 3D ones.
pub(crate) fn vtk_cell_dimension(id: i64) -> Option<u8> {
    Some(match id {
        0..=2 => 0,
        3 | 4 | 21 | 35 | 68 | 75 => 1,
        5..=9 | 22 | 23 | 28 | 30 | 34 | 36 | 41 | 69 | 70 | 76 | 77 => 2,
        10..=16 | 24..=27 | 29 | 31..=33 | 37..=39 | 42 | 71..=74 | 78..=81 => 3,
        _ => return None,
    })
}

pub(crate) fn vtk_type_name(id: i64) -> String {
    match id {
        11 => "VTK_VOXEL".into(),
        15 => "VTK_PENTAGONAL_PRISM".into(),
        16 => "VTK_HEXAGONAL_PRISM".into(),
        24 => "VTK_QUADRATIC_TETRA".into(),
        25 => "VTK_QUADRATIC_HEXAHEDRON".into(),
        26 => "VTK_QUADRATIC_WEDGE".into(),
        27 => "VTK_QUADRATIC_PYRAMID".into(),
        29 => "VTK_TRIQUADRATIC_HEXAHEDRON".into(),
        42 => "VTK_POLYHEDRON".into(),
        _ => format!("VTK cell type {id}"),
    }
}

/// A cell from VTK's type id and nodes: Ok(None) for lower-dimensional cells
/// (skipped), a voxel converted to a hexahedron, an error for other 3D types.
pub(crate) fn vtk_cell(
    format: VolumeFormat,
    at: impl Fn() -> String,
    index: usize,
    type_id: i64,
    nodes: &[i64],
) -> Result<Option<Cell>, MeshReadError> {
    let to_u32 = |v: i64| {
        u32::try_from(v).map_err(|_| MeshReadError::Syntax {
            format,
            at: at(),
            message: format!("cell {index}: node id {v} is negative or beyond 2^32"),
        })
    };
    let mut ids = [0u32; 8];
    let (kind, order): (CellKind, &[usize]) = match type_id {
        10 => (CellKind::Tetrahedron, &[0, 1, 2, 3]),
        12 => (CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]),
        13 => (CellKind::Prism, &[0, 1, 2, 3, 4, 5]),
        14 => (CellKind::Pyramid, &[0, 1, 2, 3, 4]),
        // A voxel's nodes run in x-fastest lattice order; as a hexahedron 2↔3 and 6↔7.
        11 => (CellKind::Hexahedron, &[0, 1, 3, 2, 4, 5, 7, 6]),
        t => {
            return match vtk_cell_dimension(t) {
                Some(d) if d < 3 => Ok(None),
                Some(_) => Err(MeshReadError::UnsupportedCell {
                    format,
                    at: at(),
                    cell: index,
                    type_name: vtk_type_name(t),
                }),
                None => Err(MeshReadError::Syntax {
                    format,
                    at: at(),
                    message: format!("cell {index} has the unknown VTK cell type {t}"),
                }),
            }
        }
    };
    if nodes.len() != order.len() {
        return Err(MeshReadError::Syntax {
            format,
            at: at(),
            message: format!(
                "cell {index} is a {} but has {} nodes, not {}",
                kind.name(),
                nodes.len(),
                order.len()
            ),
        });
    }
    for (slot, &o) in ids.iter_mut().zip(order) {
        *slot = to_u32(nodes[o])?;
    }
    Ok(Cell::new(kind, &ids[..order.len()]))
}

#[cfg(test)]
mod tests;
