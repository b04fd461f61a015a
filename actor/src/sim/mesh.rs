//! Reading the vertices of collision meshes: STL (binary and ASCII) and Wavefront OBJ.

use std::path::Path;

/// The vertices of a mesh file, chosen by extension; an error says what is wrong.
pub fn load_points(path: &Path) -> Result<Vec<[f32; 3]>, String> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let points = match ext.as_str() {
        "stl" => stl_points(&bytes)?,
        "obj" => obj_points(&bytes)?,
        other => {
            return Err(format!(
                "unsupported mesh format {other:?} (collision meshes must be .stl or .obj)"
            ))
        }
    };
    if points.len() < 4 {
        return Err(format!("only {} vertices", points.len()));
    }
    if points.iter().flatten().any(|v| !v.is_finite()) {
        return Err("a vertex is NaN or infinite".into());
    }
    Ok(points)
}

fn stl_points(bytes: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    // Binary STL: 80-byte header, u32 triangle count, 50 bytes per triangle. An ASCII file can
    // also start with "solid", so the size decides.
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as usize;
        if n.checked_mul(50).and_then(|b| b.checked_add(84)) == Some(bytes.len()) {
            let mut points = Vec::with_capacity(n * 3);
            for t in 0..n {
                let tri = &bytes[84 + t * 50..84 + (t + 1) * 50];
                for v in 0..3 {
                    let at = 12 + v * 12;
                    let f = |k: usize| {
                        let o = at + 4 * k;
                        f32::from_le_bytes([tri[o], tri[o + 1], tri[o + 2], tri[o + 3]])
                    };
                    points.push([f(0), f(1), f(2)]);
                }
            }
            return Ok(points);
        }
    }
    let text = std::str::from_utf8(bytes).map_err(|_| {
        "neither a binary STL (size does not match its triangle count) nor ASCII".to_string()
    })?;
    if !text.trim_start().starts_with("solid") {
        return Err("not an STL file: no 'solid' header and not binary".into());
    }
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        if it.next() == Some("vertex") {
            points
                .push(three_floats(&mut it).ok_or_else(|| format!("line {}: bad vertex", n + 1))?);
        }
    }
    Ok(points)
}

fn obj_points(bytes: &[u8]) -> Result<Vec<[f32; 3]>, String> {
    let text = std::str::from_utf8(bytes).map_err(|_| "OBJ file is not UTF-8 text".to_string())?;
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let mut it = line.split_whitespace();
        if it.next() == Some("v") {
            points
                .push(three_floats(&mut it).ok_or_else(|| format!("line {}: bad vertex", n + 1))?);
        }
    }
    Ok(points)
}

fn three_floats<'a>(it: &mut impl Iterator<Item = &'a str>) -> Option<[f32; 3]> {
    Some([
        it.next()?.parse().ok()?,
        it.next()?.parse().ok()?,
        it.next()?.parse().ok()?,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_binary_stl() -> Vec<u8> {
        let mut b = vec![0u8; 80];
        let tris: [[[f32; 3]; 3]; 4] = [
            [[0., 0., 0.], [1., 0., 0.], [0., 1., 0.]],
            [[0., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
            [[0., 0., 0.], [0., 0., 1.], [1., 0., 0.]],
            [[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
        ];
        b.extend_from_slice(&(tris.len() as u32).to_le_bytes());
        for t in tris {
            b.extend_from_slice(&[0u8; 12]);
            for v in t {
                for c in v {
                    b.extend_from_slice(&c.to_le_bytes());
                }
            }
            b.extend_from_slice(&[0u8; 2]);
        }
        b
    }

    #[test]
    fn reads_binary_and_ascii_stl_and_obj() {
        assert_eq!(stl_points(&cube_binary_stl()).expect("binary").len(), 12);
        let ascii = "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid t\n";
        assert_eq!(
            stl_points(ascii.as_bytes()).expect("ascii"),
            vec![[0., 0., 0.], [1., 0., 0.], [0., 1., 0.]]
        );
        let obj = "# tetra\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n";
        assert_eq!(obj_points(obj.as_bytes()).expect("obj").len(), 4);
        assert!(stl_points(b"garbage that is neither").is_err());
    }
}
