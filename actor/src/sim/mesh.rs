//! Triangle meshes of simple solids for the camera (boxes, prisms, convex hulls).

use nalgebra::{Point3, Vector3};

use crate::vision::scene::Mesh;

/// An axis-aligned box with half extents `h` centred at `c`, one colour.
pub fn cuboid(c: Vector3<f32>, h: Vector3<f32>, color: [f32; 3]) -> Mesh {
    let mut vertices = Vec::with_capacity(8);
    for i in 0..8 {
        let s = |bit: usize| if i & bit != 0 { 1.0 } else { -1.0 };
        vertices.push(Point3::from(c + Vector3::new(s(1) * h.x, s(2) * h.y, s(4) * h.z)));
    }
    // Faces wound counter-clockwise seen from outside.
    let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
    let mut triangles = Vec::with_capacity(12);
    for q in quads {
        triangles.push([q[0], q[1], q[2]]);
        triangles.push([q[0], q[2], q[3]]);
    }
    Mesh { colors: vec![color; vertices.len()], vertices, triangles }
}

/// A closed prism of `sides` sides and `radius` around the segment a -> b (a cylinder stand-in).
pub fn prism(a: Vector3<f32>, b: Vector3<f32>, radius: f32, sides: usize, color: [f32; 3]) -> Mesh {
    let axis = (b - a).try_normalize(1e-9).unwrap_or_else(Vector3::z);
    let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let u = axis.cross(&helper).normalize();
    let v = axis.cross(&u);
    let mut vertices = Vec::with_capacity(2 * sides + 2);
    for end in [a, b] {
        for k in 0..sides {
            let t = k as f32 / sides as f32 * std::f32::consts::TAU;
            vertices.push(Point3::from(end + radius * (t.cos() * u + t.sin() * v)));
        }
    }
    let (ca, cb) = (vertices.len() as u32, vertices.len() as u32 + 1);
    vertices.push(Point3::from(a));
    vertices.push(Point3::from(b));
    let n = sides as u32;
    let mut triangles = Vec::with_capacity(4 * sides);
    for k in 0..n {
        let k1 = (k + 1) % n;
        triangles.push([k, k1, n + k1]);
        triangles.push([k, n + k1, n + k]);
        triangles.push([ca, k1, k]);
        triangles.push([cb, n + k, n + k1]);
    }
    Mesh { colors: vec![color; vertices.len()], vertices, triangles }
}

/// Appends `other` to `mesh`.
pub fn merge(mesh: &mut Mesh, other: Mesh) {
    let offset = mesh.vertices.len() as u32;
    mesh.vertices.extend(other.vertices);
    mesh.colors.extend(other.colors);
    mesh.triangles.extend(other.triangles.into_iter().map(|t| t.map(|i| i + offset)));
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Signed volume by the divergence theorem: positive iff the faces wind outwards.
    fn volume(m: &Mesh) -> f32 {
        m.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn solids_are_closed_and_outward() {
        let b = cuboid(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.5, 1.0, 2.0), [1.0; 3]);
        assert!((volume(&b) - 8.0).abs() < 1e-4);
        let p = prism(Vector3::zeros(), Vector3::new(0.0, 0.0, 2.0), 1.0, 64, [1.0; 3]);
        assert!((volume(&p) - 2.0 * std::f32::consts::PI).abs() < 0.02, "{}", volume(&p));
        let mut m = b.clone();
        merge(&mut m, p.clone());
        assert_eq!(m.vertices.len(), b.vertices.len() + p.vertices.len());
        assert!((volume(&m) - volume(&b) - volume(&p)).abs() < 1e-3);
    }
}
