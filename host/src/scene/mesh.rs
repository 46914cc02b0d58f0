//! Triangle meshes with a UV atlas, read from and written to Wavefront OBJ.

use glam::{DVec2, DVec3};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Largest OBJ file [`Mesh::load_obj`] reads: 2 GiB (about 20 M triangles
/// with UVs and normals; the text is held whole while it is parsed).
pub const MAX_OBJ_BYTES: u64 = 2 << 30;

/// The whole text of a regular file of at most [`MAX_OBJ_BYTES`], or why not.
fn read_bounded(path: &Path) -> Result<String, String> {
    use std::io::Read as _;
    // Checked before opening: opening a FIFO blocks, and a device never ends.
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if !meta.is_file() {
        return Err("not a regular file".to_owned());
    }
    if meta.len() > MAX_OBJ_BYTES {
        return Err(format!(
            "{} bytes, more than the {MAX_OBJ_BYTES} a mesh may have",
            meta.len()
        ));
    }
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    // A file that grows while it is read stops at the cap all the same.
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(MAX_OBJ_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| e.to_string())?;
    if bytes.len() as u64 > MAX_OBJ_BYTES {
        return Err(format!(
            "more than the {MAX_OBJ_BYTES} bytes a mesh may have"
        ));
    }
    String::from_utf8(bytes).map_err(|_| "stream did not contain valid UTF-8".to_owned())
}

#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("{path}: cannot read mesh: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}:{line}: face without texture coordinates (every face needs `vt`)")]
    FaceWithoutUv { path: PathBuf, line: usize },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("{path}: cannot write mesh: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// An indexed triangle mesh in world coordinates (metres). Every vertex has
/// one position, one unit normal and one UV: vertices on UV seams are split.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub positions: Vec<DVec3>,
    pub normals: Vec<DVec3>,
    pub uvs: Vec<DVec2>,
    pub triangles: Vec<[u32; 3]>,
}

/// Which way the triangles of a closed mesh face (counter-clockwise
/// winding seen from the side they face).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Closure {
    Outward,
    Inward,
}

impl Mesh {
    /// Loads an OBJ (polygons triangulated, all objects merged). Normals are
    /// computed (area-weighted) when the file has none. The file must be a
    /// regular file (not a device or a FIFO) of at most [`MAX_OBJ_BYTES`].
    pub fn load_obj(path: &Path) -> Result<Self, MeshError> {
        let text = read_bounded(path).map_err(|reason| MeshError::Read {
            path: path.to_owned(),
            reason,
        })?;
        // tobj silently tolerates faces without `vt`; the capture format
        // requires them, and the user needs the line to fix the file.
        for (i, line) in text.lines().enumerate() {
            let mut tokens = line.split_whitespace();
            if tokens.next() != Some("f") {
                continue;
            }
            for vertex in tokens {
                let mut parts = vertex.split('/');
                let _position = parts.next();
                if parts.next().is_none_or(str::is_empty) {
                    return Err(MeshError::FaceWithoutUv {
                        path: path.to_owned(),
                        line: i + 1,
                    });
                }
            }
        }
        let options = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ..Default::default()
        };
        let (models, _materials) = tobj::load_obj_buf(&mut text.as_bytes(), &options, |_| {
            Err(tobj::LoadError::OpenFileFailed)
        })
        .map_err(|e| MeshError::Read {
            path: path.to_owned(),
            reason: e.to_string(),
        })?;
        let mut mesh = Mesh::default();
        let mut any_missing_normals = false;
        for model in &models {
            let m = &model.mesh;
            let base = mesh.positions.len() as u32;
            let count = m.positions.len() / 3;
            if m.texcoords.len() / 2 != count {
                return Err(MeshError::Invalid {
                    path: path.to_owned(),
                    reason: format!(
                        "object `{}` has faces without texture coordinates",
                        model.name
                    ),
                });
            }
            for i in 0..count {
                mesh.positions.push(DVec3::new(
                    m.positions[3 * i] as f64,
                    m.positions[3 * i + 1] as f64,
                    m.positions[3 * i + 2] as f64,
                ));
                mesh.uvs.push(DVec2::new(
                    m.texcoords[2 * i] as f64,
                    m.texcoords[2 * i + 1] as f64,
                ));
                if m.normals.len() / 3 == count {
                    mesh.normals.push(DVec3::new(
                        m.normals[3 * i] as f64,
                        m.normals[3 * i + 1] as f64,
                        m.normals[3 * i + 2] as f64,
                    ));
                } else {
                    any_missing_normals = true;
                    mesh.normals.push(DVec3::ZERO);
                }
            }
            for t in m.indices.chunks_exact(3) {
                mesh.triangles.push([base + t[0], base + t[1], base + t[2]]);
            }
        }
        if mesh.triangles.is_empty() {
            return Err(MeshError::Invalid {
                path: path.to_owned(),
                reason: "mesh has no faces".into(),
            });
        }
        if any_missing_normals {
            mesh.compute_normals();
        }
        mesh.validate().map_err(|reason| MeshError::Invalid {
            path: path.to_owned(),
            reason,
        })?;
        Ok(mesh)
    }

    /// Checks the invariants the reconstruction relies on.
    pub fn validate(&self) -> Result<(), String> {
        for (i, p) in self.positions.iter().enumerate() {
            if !p.is_finite() {
                return Err(format!("vertex {i}: position is not finite"));
            }
        }
        for (i, uv) in self.uvs.iter().enumerate() {
            if !uv.is_finite() || uv.min_element() < -1e-6 || uv.max_element() > 1.0 + 1e-6 {
                return Err(format!("vertex {i}: UV {uv} outside [0,1]²"));
            }
        }
        if self.normals.len() != self.positions.len() || self.uvs.len() != self.positions.len() {
            return Err("vertex attribute counts differ".into());
        }
        for (i, t) in self.triangles.iter().enumerate() {
            if t.iter().any(|&v| v as usize >= self.positions.len()) {
                return Err(format!("face {i}: vertex index out of range"));
            }
        }
        Ok(())
    }

    /// Area-weighted vertex normals; degenerate triangles contribute nothing.
    pub fn compute_normals(&mut self) {
        let mut normals = vec![DVec3::ZERO; self.positions.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.positions[i as usize]);
            let n = (b - a).cross(c - a); // length = 2 × area
            for &i in t {
                normals[i as usize] += n;
            }
        }
        self.normals = normals
            .into_iter()
            .map(|n| n.try_normalize().unwrap_or(DVec3::Y))
            .collect();
    }

    /// Centre and radius of a bounding sphere (box centre, max distance).
    pub fn bounding_sphere(&self) -> (DVec3, f64) {
        let (min, max) = self.bounds();
        let centre = (min + max) * 0.5;
        let radius = self
            .positions
            .iter()
            .map(|p| p.distance(centre))
            .fold(0.0, f64::max);
        (centre, radius)
    }

    pub fn bounds(&self) -> (DVec3, DVec3) {
        self.positions.iter().fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        )
    }

    /// Geometric (face) normal of a triangle, or None when degenerate.
    pub fn face_normal(&self, triangle: usize) -> Option<DVec3> {
        let [a, b, c] = self.triangles[triangle].map(|i| self.positions[i as usize]);
        (b - a).cross(c - a).try_normalize()
    }

    /// Interpolated unit shading normal at barycentrics (w0, w1, w2).
    pub fn shading_normal(&self, triangle: usize, bary: DVec3) -> DVec3 {
        let [a, b, c] = self.triangles[triangle].map(|i| self.normals[i as usize]);
        (a * bary.x + b * bary.y + c * bary.z)
            .try_normalize()
            .or_else(|| self.face_normal(triangle))
            .unwrap_or(DVec3::Y)
    }

    pub fn position(&self, triangle: usize, bary: DVec3) -> DVec3 {
        let [a, b, c] = self.triangles[triangle].map(|i| self.positions[i as usize]);
        a * bary.x + b * bary.y + c * bary.z
    }

    pub fn uv(&self, triangle: usize, bary: DVec3) -> DVec2 {
        let [a, b, c] = self.triangles[triangle].map(|i| self.uvs[i as usize]);
        a * bary.x + b * bary.y + c * bary.z
    }

    /// Writes OBJ with `v`, `vt`, `vn` and 1-based `f v/vt/vn` faces.
    pub fn write_obj(&self, path: &Path) -> Result<(), MeshError> {
        let mut s = String::new();
        let _ = writeln!(s, "# written by rhocap");
        for p in &self.positions {
            let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
        }
        for t in &self.uvs {
            let _ = writeln!(s, "vt {} {}", t.x, t.y);
        }
        for n in &self.normals {
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        }
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| i + 1);
            let _ = writeln!(s, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}");
        }
        std::fs::write(path, s).map_err(|source| MeshError::Write {
            path: path.to_owned(),
            source,
        })
    }

    /// Whether every part of the mesh is a closed, consistently wound
    /// surface, and which way it faces: each edge between welded positions
    /// (UV seams split vertices, not the surface) is used exactly once in
    /// each direction, degenerate triangles aside, and every part's signed
    /// volume has the same sign. Along any ray from outside, the first
    /// surface such a mesh meets faces the ray's origin (shadow maps draw
    /// only those faces). `None` for anything else (open or non-manifold
    /// edges, mixed or zero volumes).
    pub fn closure(&self) -> Option<Closure> {
        use rayon::prelude::*;
        let (centre, radius) = self.bounding_sphere();
        // Positions a billionth of the mesh's size apart are one (seams of
        // generated meshes differ in the last bits); rounding puts exact
        // values such as 0 at a cell's centre, not at its edge. Sorted,
        // not hashed: a million triangles' welding and edges in parallel.
        let cell = radius.max(f64::MIN_POSITIVE) * 1e-9;
        let mut keyed: Vec<([i64; 3], u32)> = self
            .positions
            .par_iter()
            .enumerate()
            .map(|(i, p)| {
                let d = (*p - centre) / cell;
                ([d.x, d.y, d.z].map(|v| v.round() as i64), i as u32)
            })
            .collect();
        keyed.par_sort_unstable();
        let mut ids = vec![0u32; self.positions.len()];
        let mut welded = 0u32;
        for (k, (key, i)) in keyed.iter().enumerate() {
            if k > 0 && keyed[k - 1].0 != *key {
                welded += 1;
            }
            ids[*i as usize] = welded;
        }
        let welded = if keyed.is_empty() { 0 } else { welded + 1 };
        // An edge's key holds two point ids of 31 bits.
        if welded > 1 << 31 {
            return None;
        }
        let corners = |tri: &[u32; 3]| tri.map(|i| ids[i as usize]);
        let kept = |[a, b, c]: &[u32; 3]| a != b && b != c && c != a;
        // Each edge as (lower, higher) point and its direction: a closed,
        // consistently wound surface uses each exactly once each way, so
        // sorted they pair up as (edge, 0), (edge, 1).
        let mut edges: Vec<u64> = self
            .triangles
            .par_iter()
            .map(corners)
            .filter(kept)
            .flat_map_iter(|[a, b, c]| {
                [(a, b), (b, c), (c, a)].map(|(u, v)| {
                    ((u64::from(u.min(v)) << 32 | u64::from(u.max(v))) << 1) | u64::from(u > v)
                })
            })
            .collect();
        edges.par_sort_unstable();
        if edges.is_empty()
            || !edges
                .par_chunks(2)
                .all(|e| e.len() == 2 && e[0] & 1 == 0 && e[1] == e[0] + 1)
        {
            return None;
        }
        let mut parent: Vec<u32> = (0..welded).collect();
        fn root(parent: &mut [u32], mut i: u32) -> u32 {
            while parent[i as usize] != i {
                parent[i as usize] = parent[parent[i as usize] as usize];
                i = parent[i as usize];
            }
            i
        }
        for pair in edges.chunks_exact(2) {
            let (u, v) = (
                (pair[0] >> 33) as u32,
                ((pair[0] >> 1) & 0xffff_ffff) as u32,
            );
            let (ru, rv) = (root(&mut parent, u), root(&mut parent, v));
            parent[ru as usize] = rv;
        }
        // Each part's signed volume, summed in triangle order.
        let mut volumes = vec![0f64; welded as usize];
        let mut has_volume = vec![false; welded as usize];
        for tri in &self.triangles {
            let c = corners(tri);
            if !kept(&c) {
                continue;
            }
            let r = root(&mut parent, c[0]) as usize;
            let [p, q, w] = tri.map(|i| self.positions[i as usize] - centre);
            volumes[r] += p.dot(q.cross(w)) / 6.0;
            has_volume[r] = true;
        }
        let parts = || {
            (0..welded as usize)
                .filter(|&r| has_volume[r])
                .map(|r| volumes[r])
        };
        if parts().all(|v| v > 0.0) {
            Some(Closure::Outward)
        } else if parts().all(|v| v < 0.0) {
            Some(Closure::Inward)
        } else {
            None
        }
    }

    /// Appends another mesh (for building scenes from parts).
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.uvs.extend_from_slice(&other.uvs);
        self.triangles
            .extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A closed UV sphere (its seam splits vertices) faces outward, the
    /// same turned inside out inward; an open or a mixed mesh is neither.
    #[test]
    fn closure_of_closed_open_and_mixed_meshes() {
        let sphere = crate::scene::shapes::uv_sphere(12);
        assert_eq!(sphere.closure(), Some(Closure::Outward));
        let mut inside_out = sphere.clone();
        for t in &mut inside_out.triangles {
            t.swap(1, 2);
        }
        assert_eq!(inside_out.closure(), Some(Closure::Inward));
        let mut open = sphere.clone();
        open.triangles.pop();
        assert_eq!(open.closure(), None);
        let mut mixed = sphere.clone();
        let mut far = inside_out.clone();
        for p in &mut far.positions {
            *p += DVec3::new(5.0, 0.0, 0.0);
        }
        mixed.append(&far);
        assert_eq!(mixed.closure(), None);
        let mut two = sphere.clone();
        let mut other = sphere.clone();
        for p in &mut other.positions {
            *p += DVec3::new(5.0, 0.0, 0.0);
        }
        two.append(&other);
        assert_eq!(two.closure(), Some(Closure::Outward));
        // The same surface twice over: each edge used twice each way.
        let mut doubled = sphere.clone();
        doubled.append(&sphere);
        assert_eq!(doubled.closure(), None);
        // A degenerate triangle changes nothing.
        let mut degenerate = sphere.clone();
        degenerate.triangles.push([0, 0, 1]);
        assert_eq!(degenerate.closure(), Some(Closure::Outward));
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn quad_obj_reads_uvs_and_computes_normals() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "q.obj",
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n",
        );
        let m = Mesh::load_obj(&p).unwrap();
        assert_eq!(m.triangles.len(), 2);
        // The OBJ UV of vertex 3 is (1,1): the hand-computed corner.
        let i = m
            .positions
            .iter()
            .position(|p| *p == DVec3::new(1.0, 1.0, 0.0))
            .unwrap();
        assert_eq!(m.uvs[i], DVec2::new(1.0, 1.0));
        for n in &m.normals {
            assert!((n.z - 1.0).abs() < 1e-12, "{n}");
        }
    }

    #[test]
    fn face_without_uv_is_an_error_naming_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "bad.obj",
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nf 1/1 2/2 3/3\nf 1 2 3\n",
        );
        let e = Mesh::load_obj(&p).unwrap_err().to_string();
        assert!(
            e.contains("bad.obj:8") && e.contains("texture coordinates"),
            "{e}"
        );
        let p = write(
            dir.path(),
            "bad2.obj",
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1//1 2//1 3//1\n",
        );
        assert!(
            Mesh::load_obj(&p)
                .unwrap_err()
                .to_string()
                .contains("bad2.obj:4")
        );
    }

    /// What is not a mesh file is refused before it is read, naming it.
    #[test]
    fn only_a_regular_file_under_the_cap_is_read() {
        fn check(path: &Path, expect: &str) {
            let got = match Mesh::load_obj(path) {
                Ok(m) => format!("ok, {} triangles", m.triangles.len()),
                Err(e) => e.to_string(),
            };
            assert_eq!(got, expect);
        }
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        check(
            &write(
                d,
                "t.obj",
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n",
            ),
            "ok, 1 triangles",
        );
        check(
            d,
            &format!("{}: cannot read mesh: not a regular file", d.display()),
        );
        #[cfg(unix)]
        {
            check(
                Path::new("/dev/zero"),
                "/dev/zero: cannot read mesh: not a regular file",
            );
            // A symbolic link to a device is the device.
            let link = d.join("link.obj");
            std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
            check(
                &link,
                &format!("{}: cannot read mesh: not a regular file", link.display()),
            );
        }
        // A sparse file over the cap: its size is known without reading it.
        let big = d.join("big.obj");
        std::fs::File::create(&big)
            .unwrap()
            .set_len(MAX_OBJ_BYTES + 1)
            .unwrap();
        check(
            &big,
            &format!(
                "{}: cannot read mesh: 2147483649 bytes, more than the 2147483648 a mesh may have",
                big.display()
            ),
        );
    }

    #[test]
    fn obj_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = Mesh {
            positions: vec![DVec3::ZERO, DVec3::X, DVec3::Y],
            normals: vec![DVec3::Z; 3],
            uvs: vec![DVec2::ZERO, DVec2::X, DVec2::Y],
            triangles: vec![[0, 1, 2]],
        };
        let p = dir.path().join("t.obj");
        m.write_obj(&p).unwrap();
        let back = Mesh::load_obj(&p).unwrap();
        assert_eq!(back.triangles.len(), 1);
        assert_eq!(back.uvs.len(), 3);
        m.compute_normals();
        assert_eq!(m.normals[0], DVec3::Z);
    }
}
