//! The 18 PokeFlex objects with their published dimensions, weight and stiffness (the paper's
//! object table, embedded from `data/pokeflex_objects.csv`), and their template meshes.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};
use crate::mesh::TriMesh;
use crate::shapes::{ShapeKind, build_shape};

/// The embedded object table.
pub const OBJECT_TABLE_CSV: &str = include_str!("../data/pokeflex_objects.csv");

/// How the table describes an object's dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DimensionKind {
    /// Sphere-like: one diameter.
    Diameter,
    /// Cylinder-like: diameter and height.
    DiameterHeight,
    /// Cube: one edge length.
    Edge,
    /// Irregular: bounding box length, width, height.
    BoundingBox,
}

/// One row of the object table plus the template shape family chosen for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectSpec {
    /// Object name, e.g. `foam_dice`.
    pub name: String,
    /// Weight, grams.
    pub weight_g: f64,
    /// How `dims_cm` is to be read.
    pub dimension_kind: DimensionKind,
    /// The published dimensions, centimetres (1–3 values).
    pub dims_cm: Vec<f64>,
    /// Published stiffness (Hooke's law, RANSAC), N/m.
    pub stiffness_n_per_m: f64,
    /// Poking frames captured in the dataset.
    pub total_frames: u32,
    /// Poking frames in contact in the dataset.
    pub frames_in_contact: u32,
    /// Whether the object is 3D-printed (TPU).
    pub printed: bool,
    /// Template shape family.
    pub shape: ShapeKind,
}

impl ObjectSpec {
    /// Mass, kilograms.
    pub fn mass_kg(&self) -> f64 {
        self.weight_g * 1e-3
    }

    /// Bounding-box extent of the template at rest (x, y, z), metres. Sphere-like objects are
    /// `D x D x D` (a half sphere `D x D x D/2`), cylinders `D x D x H`, cubes `L x L x L`,
    /// irregular shapes `L x W x H`.
    pub fn extent_m(&self) -> Vector3<f64> {
        let d = |i: usize| self.dims_cm[i] * 0.01;
        match self.dimension_kind {
            DimensionKind::Diameter if self.shape == ShapeKind::HalfSphere => {
                Vector3::new(d(0), d(0), 0.5 * d(0))
            }
            DimensionKind::Diameter | DimensionKind::Edge => Vector3::new(d(0), d(0), d(0)),
            DimensionKind::DiameterHeight => Vector3::new(d(0), d(0), d(1)),
            DimensionKind::BoundingBox => Vector3::new(d(0), d(1), d(2)),
        }
    }

    /// The template mesh in the object frame (base on `z = 0`, centred on the `z` axis).
    pub fn template_mesh(&self) -> TriMesh {
        build_shape(self.shape, self.extent_m())
    }
}

fn shape_for(name: &str) -> Option<ShapeKind> {
    Some(match name {
        "beanbag" => ShapeKind::Cylinder { edge_exponent: 3 },
        "foam_cylinder" => ShapeKind::Cylinder { edge_exponent: 10 },
        "foam_dice" => ShapeKind::RoundedBox { edge_exponent: 10 },
        "foam_half_sphere" => ShapeKind::HalfSphere,
        "memory_foam" => ShapeKind::RoundedBox { edge_exponent: 8 },
        "pillow" => ShapeKind::Pillow,
        "plush_dice" => ShapeKind::RoundedBox { edge_exponent: 4 },
        "plush_moon" => ShapeKind::CrateredSphere,
        "plush_octopus" => ShapeKind::Octopus,
        "plush_turtle" => ShapeKind::Turtle,
        "plush_volleyball" => ShapeKind::PanelBall,
        "sponge" => ShapeKind::RoundedBox { edge_exponent: 12 },
        "toilet_paper_roll" => ShapeKind::HollowRoll,
        "printed_bunny" => ShapeKind::Bunny,
        "printed_cylinder" => ShapeKind::Cylinder { edge_exponent: 12 },
        "printed_heart" => ShapeKind::Heart,
        "printed_pizza" => ShapeKind::PizzaSlice,
        "printed_pyramid" => ShapeKind::Pyramid,
        _ => return None,
    })
}

const COLUMNS: [&str; 10] = [
    "name",
    "weight_g",
    "shape",
    "dim1_cm",
    "dim2_cm",
    "dim3_cm",
    "stiffness_n_per_m",
    "total_frames",
    "frames_in_contact",
    "printed",
];

/// Parses an object table in the format of `data/pokeflex_objects.csv` (`#` comment lines, one
/// header line, then one object per line).
pub fn parse_object_table(csv: &str) -> Result<Vec<ObjectSpec>> {
    let mut out = Vec::new();
    let mut header_seen = false;
    for (i, raw) in csv.lines().enumerate() {
        let line = i + 1;
        let text = raw.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = text.split(',').map(str::trim).collect();
        if !header_seen {
            if fields != COLUMNS {
                return Err(SimError::ObjectTable {
                    line,
                    field: "header",
                    value: text.to_string(),
                    message: format!("expected columns {}", COLUMNS.join(",")),
                });
            }
            header_seen = true;
            continue;
        }
        if fields.len() != COLUMNS.len() {
            return Err(SimError::ObjectTable {
                line,
                field: "row",
                value: text.to_string(),
                message: format!("expected {} fields, got {}", COLUMNS.len(), fields.len()),
            });
        }
        let err = |field: &'static str, value: &str, message: &str| SimError::ObjectTable {
            line,
            field,
            value: value.to_string(),
            message: message.to_string(),
        };
        let positive = |field: &'static str, idx: usize| -> Result<f64> {
            let v: f64 = fields[idx]
                .parse()
                .map_err(|_| err(field, fields[idx], "not a number"))?;
            if !(v.is_finite() && v > 0.0) {
                return Err(err(field, fields[idx], "must be a positive number"));
            }
            Ok(v)
        };
        let count = |field: &'static str, idx: usize| -> Result<u32> {
            fields[idx]
                .parse()
                .map_err(|_| err(field, fields[idx], "not a non-negative integer"))
        };
        let name = fields[0].to_string();
        let shape = shape_for(&name)
            .ok_or_else(|| err("name", &name, "no template shape for this object"))?;
        let (dimension_kind, n_dims) = match fields[2] {
            "D" => (DimensionKind::Diameter, 1),
            "DxH" => (DimensionKind::DiameterHeight, 2),
            "L" => (DimensionKind::Edge, 1),
            "LxWxH" => (DimensionKind::BoundingBox, 3),
            other => return Err(err("shape", other, "expected D, DxH, L or LxWxH")),
        };
        let mut dims_cm = Vec::with_capacity(n_dims);
        for (k, field) in ["dim1_cm", "dim2_cm", "dim3_cm"].into_iter().enumerate() {
            if k < n_dims {
                dims_cm.push(positive(field, 3 + k)?);
            } else if !fields[3 + k].is_empty() {
                return Err(err(field, fields[3 + k], "must be empty for this shape"));
            }
        }
        let printed = match fields[9] {
            "true" => true,
            "false" => false,
            other => return Err(err("printed", other, "expected true or false")),
        };
        out.push(ObjectSpec {
            name,
            weight_g: positive("weight_g", 1)?,
            dimension_kind,
            dims_cm,
            stiffness_n_per_m: positive("stiffness_n_per_m", 6)?,
            total_frames: count("total_frames", 7)?,
            frames_in_contact: count("frames_in_contact", 8)?,
            printed,
            shape,
        });
    }
    if !header_seen {
        return Err(SimError::ObjectTable {
            line: 0,
            field: "header",
            value: String::new(),
            message: "table has no header line".into(),
        });
    }
    Ok(out)
}

/// All 18 objects of the embedded table, in table order.
pub fn all_objects() -> Vec<ObjectSpec> {
    static TABLE: std::sync::OnceLock<Vec<ObjectSpec>> = std::sync::OnceLock::new();
    TABLE
        .get_or_init(|| {
            // The embedded table is part of the crate and checked by the unit tests below; a
            // parse failure is a build defect, not a run-time condition.
            parse_object_table(OBJECT_TABLE_CSV).expect("embedded object table parses")
        })
        .clone()
}

/// Looks up one object by name.
pub fn object(name: &str) -> Result<ObjectSpec> {
    let all = all_objects();
    match all.iter().position(|o| o.name == name) {
        Some(i) => Ok(all[i].clone()),
        None => Err(SimError::UnknownObject {
            name: name.to_string(),
            known: all
                .iter()
                .map(|o| o.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_table_has_the_18_published_objects() {
        let all = all_objects();
        assert_eq!(all.len(), 18);
        let dice = object("foam_dice").unwrap();
        assert_eq!(dice.stiffness_n_per_m, 748.0);
        assert_eq!(dice.weight_g, 140.0);
        assert!((dice.extent_m() - Vector3::new(0.155, 0.155, 0.155)).norm() < 1e-12);
        let roll = object("toilet_paper_roll").unwrap();
        assert!((roll.extent_m() - Vector3::new(0.105, 0.105, 0.095)).norm() < 1e-12);
        let k: Vec<f64> = all.iter().map(|o| o.stiffness_n_per_m).collect();
        assert_eq!(k.iter().cloned().fold(f64::INFINITY, f64::min), 149.0);
        assert_eq!(k.iter().cloned().fold(0.0, f64::max), 2156.0);
        assert_eq!(all.iter().filter(|o| o.printed).count(), 5);
    }

    #[test]
    fn bad_rows_name_line_and_field() {
        let head = "name,weight_g,shape,dim1_cm,dim2_cm,dim3_cm,stiffness_n_per_m,total_frames,frames_in_contact,printed\n";
        let e = parse_object_table(&format!(
            "{head}sponge,28,LxWxH,22,12,x,1045,775,490,false\n"
        ))
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "object table line 2: field `dim3_cm`: not a number (value \"x\")"
        );
        let e = parse_object_table(&format!("{head}sponge,28,Q,22,12,6,1045,775,490,false\n"))
            .unwrap_err();
        assert!(e.to_string().contains("field `shape`"), "{e}");
        let e =
            parse_object_table(&format!("{head}rock,28,L,22,,,1045,775,490,false\n")).unwrap_err();
        assert!(e.to_string().contains("no template shape"), "{e}");
        let e = parse_object_table(&format!("{head}sponge,-1,L,22,,,1045,775,490,false\n"))
            .unwrap_err();
        assert!(e.to_string().contains("weight_g"), "{e}");
        assert!(
            object("brick")
                .unwrap_err()
                .to_string()
                .contains("foam_dice")
        );
    }
}
