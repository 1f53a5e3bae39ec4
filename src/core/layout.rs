//! The port face as data: groups (the root stage's classes; the paper's U
//! and L), the regions of each group (the classes of that group's leaf), and
//! the collision points of each region with their coordinates in mm.
//!
//! The paper's face is [`Layout::paper`]: 2 groups × 4 regions × 6 points
//! 1 mm apart. A lab describes its own port in a TOML file
//! (`Layout::from_toml_str`, with the `formats` feature) of this shape:
//!
//! ```toml
//! name = "two-by-three"
//! [[groups]]
//! name = "U"
//! [[groups.regions]]
//! name = "A"
//! points = [{ name = "A1", x_mm = -3.0, y_mm = 2.0 }, { name = "A2", x_mm = -4.0, y_mm = 2.5 }]
//! # … more regions, then the next [[groups]]
//! ```
//!
//! Regions are numbered across the whole face in file order (group 0's
//! regions first): that global index is the single-stage models' class and
//! what [`Region`](crate::core::localization::Region) holds. Points are
//! numbered the same way. Every name is unique within its kind.

use serde::{Deserialize, Serialize};

/// Most groups a layout may have (the root's classes).
pub const MAX_GROUPS: usize = 16;
/// Most regions one group may have (one leaf's classes).
pub const MAX_REGIONS_PER_GROUP: usize = 16;
/// Most points a layout may have.
pub const MAX_POINTS: usize = 65_536;

/// A port face: its groups in the root's class order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    /// A name for the face (`paper` for the built-in one).
    pub name: String,
    /// The groups, in the root's class order.
    pub groups: Vec<Group>,
}

/// One group of regions: one root class, one leaf.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Group {
    /// Its label (`U`, `L` in the paper).
    pub name: String,
    /// Its regions, in the leaf's class order.
    pub regions: Vec<RegionSpec>,
}

/// One region: one class of its group's leaf.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegionSpec {
    /// Its label (`R1` … `R8` in the paper).
    pub name: String,
    /// Its collision points (none in a layout that only names classes, as
    /// one derived from a weights file's shape).
    #[serde(default)]
    pub points: Vec<PointSpec>,
}

/// One collision point on the face.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointSpec {
    /// Its label, as a labels table names it.
    pub name: String,
    /// Horizontal coordinate on the face, mm (origin at the port's centre).
    pub x_mm: f64,
    /// Vertical coordinate, mm (up positive).
    pub y_mm: f64,
}

/// A point with where it lies in the layout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointRef<'a> {
    /// Global point index (file order).
    pub index: usize,
    /// Global region index.
    pub region: usize,
    /// Group index.
    pub group: usize,
    /// The point's index within its region (0-based).
    pub index_in_region: usize,
    /// The point itself.
    pub spec: &'a PointSpec,
}

/// Angle of the paper's region `r` (0-based) in degrees: R1–R4 in the upper
/// half at 157.5°, 112.5°, 67.5°, 22.5°, R5–R8 in the lower half at −22.5°,
/// −67.5°, −112.5°, −157.5°.
pub fn paper_region_angle_deg(r: usize) -> f64 {
    if r < 4 {
        157.5 - 45.0 * r as f64
    } else {
        -22.5 - 45.0 * (r - 4) as f64
    }
}

impl Layout {
    /// The paper's face: groups U (R1–R4) and L (R5–R8), 6 points per
    /// region 1 mm apart along its radius from 4 mm, named `R1.1` … `R8.6`
    /// (region, then 1-based radial position).
    pub fn paper() -> Layout {
        Layout::paper_with(4.0, 1.0)
    }

    /// The paper's face with another inner radius and point spacing (what
    /// `rlcnn synth` writes for its parameters).
    pub fn paper_with(inner_radius_mm: f64, point_spacing_mm: f64) -> Layout {
        let region = |r: usize| {
            let angle = paper_region_angle_deg(r).to_radians();
            RegionSpec {
                name: format!("R{}", r + 1),
                points: (0..6)
                    .map(|j| {
                        let radius = inner_radius_mm + j as f64 * point_spacing_mm;
                        PointSpec {
                            name: format!("R{}.{}", r + 1, j + 1),
                            x_mm: radius * angle.cos(),
                            y_mm: radius * angle.sin(),
                        }
                    })
                    .collect(),
            }
        };
        Layout {
            name: "paper".into(),
            groups: vec![
                Group {
                    name: "U".into(),
                    regions: (0..4).map(region).collect(),
                },
                Group {
                    name: "L".into(),
                    regions: (4..8).map(region).collect(),
                },
            ],
        }
    }

    /// A layout with only class names, from regions per group: groups `G1`…
    /// (or `U`, `L` for two groups), regions `R1`… numbered across the face,
    /// no points. What a weights file without a layout of its own implies.
    pub fn from_shape(regions_per_group: &[usize]) -> Layout {
        let two = regions_per_group.len() == 2;
        let mut next = 0;
        Layout {
            name: regions_per_group
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join("+"),
            groups: regions_per_group
                .iter()
                .enumerate()
                .map(|(g, &n)| Group {
                    name: match (two, g) {
                        (true, 0) => "U".into(),
                        (true, _) => "L".into(),
                        _ => format!("G{}", g + 1),
                    },
                    regions: (0..n)
                        .map(|_| {
                            next += 1;
                            RegionSpec {
                                name: format!("R{next}"),
                                points: Vec::new(),
                            }
                        })
                        .collect(),
                })
                .collect(),
        }
    }

    /// Regions per group, in group order: the model tree's shape.
    pub fn shape(&self) -> Vec<usize> {
        self.groups.iter().map(|g| g.regions.len()).collect()
    }

    /// Whether this is the paper's 2 × 4 shape (names and points aside).
    pub fn is_paper_shape(&self) -> bool {
        self.shape() == [4, 4]
    }

    /// Number of groups.
    pub fn group_count(&self) -> usize {
        self.groups.len()
    }

    /// Number of regions over the whole face.
    pub fn region_count(&self) -> usize {
        self.groups.iter().map(|g| g.regions.len()).sum()
    }

    /// Number of points over the whole face.
    pub fn point_count(&self) -> usize {
        self.regions().map(|(_, _, r)| r.points.len()).sum()
    }

    /// Global index of group `group`'s first region.
    pub fn region_offset(&self, group: usize) -> usize {
        self.groups[..group].iter().map(|g| g.regions.len()).sum()
    }

    /// The group of global region `region`, and its index in that group.
    pub fn group_of_region(&self, region: usize) -> Option<(usize, usize)> {
        let mut start = 0;
        for (g, group) in self.groups.iter().enumerate() {
            if region < start + group.regions.len() {
                return Some((g, region - start));
            }
            start += group.regions.len();
        }
        None
    }

    /// Every region as (global index, group index, region), in order.
    pub fn regions(&self) -> impl Iterator<Item = (usize, usize, &RegionSpec)> + '_ {
        self.groups
            .iter()
            .enumerate()
            .flat_map(|(g, group)| group.regions.iter().map(move |r| (g, r)))
            .enumerate()
            .map(|(i, (g, r))| (i, g, r))
    }

    /// Region names over the whole face, in global order.
    pub fn region_names(&self) -> Vec<&str> {
        self.regions().map(|(_, _, r)| r.name.as_str()).collect()
    }

    /// Group names, in order.
    pub fn group_names(&self) -> Vec<&str> {
        self.groups.iter().map(|g| g.name.as_str()).collect()
    }

    /// Every point with its place, in global order.
    pub fn points(&self) -> Vec<PointRef<'_>> {
        let mut out = Vec::with_capacity(self.point_count());
        for (region, group, spec) in self.regions() {
            for (index_in_region, p) in spec.points.iter().enumerate() {
                out.push(PointRef {
                    index: out.len(),
                    region,
                    group,
                    index_in_region,
                    spec: p,
                });
            }
        }
        out
    }

    /// Global index of the region named `name`.
    pub fn region_index(&self, name: &str) -> Option<usize> {
        self.regions()
            .find(|(_, _, r)| r.name == name)
            .map(|(i, _, _)| i)
    }

    /// Index of the group named `name`.
    pub fn group_index(&self, name: &str) -> Option<usize> {
        self.groups.iter().position(|g| g.name == name)
    }

    /// Global index of the point named `name`.
    pub fn point_index(&self, name: &str) -> Option<usize> {
        self.points()
            .iter()
            .find(|p| p.spec.name == name)
            .map(|p| p.index)
    }

    /// Checks the layout: at least one group, every group at least one
    /// region, within [`MAX_GROUPS`], [`MAX_REGIONS_PER_GROUP`] and
    /// [`MAX_POINTS`], names non-empty, printable and unique within their
    /// kind, coordinates finite. The message names the offending entry.
    pub fn validate(&self) -> Result<(), String> {
        if self.groups.is_empty() {
            return Err("the layout has no groups".into());
        }
        if self.groups.len() > MAX_GROUPS {
            return Err(format!(
                "{} groups; at most {MAX_GROUPS}",
                self.groups.len()
            ));
        }
        let name_ok = |kind: &str, name: &str| -> Result<(), String> {
            if name.is_empty() || name.len() > 64 {
                return Err(format!("{kind} name {name:?}: 1 to 64 characters"));
            }
            if name
                .chars()
                .any(|c| c.is_control() || c == ',' || c == '"' || c.is_whitespace())
            {
                return Err(format!(
                    "{kind} name {name:?}: no spaces, commas, quotes or control characters"
                ));
            }
            Ok(())
        };
        let mut seen = std::collections::HashSet::new();
        for g in &self.groups {
            name_ok("group", &g.name)?;
            if !seen.insert(("group", g.name.as_str())) {
                return Err(format!("group {:?} appears twice", g.name));
            }
            if g.regions.is_empty() {
                return Err(format!("group {:?} has no regions", g.name));
            }
            if g.regions.len() > MAX_REGIONS_PER_GROUP {
                return Err(format!(
                    "group {:?} has {} regions; at most {MAX_REGIONS_PER_GROUP}",
                    g.name,
                    g.regions.len()
                ));
            }
            for r in &g.regions {
                name_ok("region", &r.name)?;
                if !seen.insert(("region", r.name.as_str())) {
                    return Err(format!("region {:?} appears twice", r.name));
                }
                for p in &r.points {
                    name_ok("point", &p.name)?;
                    if !seen.insert(("point", p.name.as_str())) {
                        return Err(format!("point {:?} appears twice", p.name));
                    }
                    if !(p.x_mm.is_finite() && p.y_mm.is_finite()) {
                        return Err(format!(
                            "point {:?}: coordinates must be finite numbers of mm",
                            p.name
                        ));
                    }
                }
            }
        }
        if self.point_count() > MAX_POINTS {
            return Err(format!(
                "{} points; at most {MAX_POINTS}",
                self.point_count()
            ));
        }
        Ok(())
    }

    /// The layout as one line of JSON (how a weights file's metadata holds it).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a layout serializes")
    }

    /// A layout from [`Layout::to_json`]'s text, validated.
    pub fn from_json(text: &str) -> Result<Layout, String> {
        let layout: Layout =
            serde_json::from_str(text).map_err(|e| format!("not a layout: {e}"))?;
        layout.validate()?;
        Ok(layout)
    }

    /// A layout from a TOML file's text, validated; the error names the line
    /// or the entry.
    #[cfg(feature = "formats")]
    pub fn from_toml_str(text: &str) -> Result<Layout, String> {
        let layout: Layout = toml::from_str(text).map_err(|e| e.to_string())?;
        layout.validate()?;
        Ok(layout)
    }

    /// The layout as TOML, readable by [`Layout::from_toml_str`].
    #[cfg(feature = "formats")]
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a layout serializes to TOML")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_layout_is_two_by_four_by_six() {
        let l = Layout::paper();
        l.validate().unwrap();
        assert_eq!(l.shape(), [4, 4]);
        assert_eq!(l.region_count(), 8);
        assert_eq!(l.point_count(), 48);
        assert_eq!(l.group_of_region(5), Some((1, 1)));
        assert_eq!(l.region_index("R6"), Some(5));
        assert_eq!(l.point_index("R2.3"), Some(8));
        let p = l.points()[8];
        assert_eq!((p.region, p.group, p.index_in_region), (1, 0, 2));
        // R2 at 112.5°, 6 mm out.
        assert!((p.spec.x_mm - 6.0 * 112.5f64.to_radians().cos()).abs() < 1e-12);
        assert_eq!(Layout::from_json(&l.to_json()).unwrap(), l);
    }

    #[test]
    fn shapes_and_offsets() {
        let l = Layout::from_shape(&[3, 1, 2]);
        l.validate().unwrap();
        assert_eq!(l.group_names(), ["G1", "G2", "G3"]);
        assert_eq!(l.region_names(), ["R1", "R2", "R3", "R4", "R5", "R6"]);
        assert_eq!(l.region_offset(2), 4);
        assert_eq!(l.group_of_region(3), Some((1, 0)));
        assert_eq!(l.group_of_region(6), None);
        assert_eq!(Layout::from_shape(&[4, 4]).group_names(), ["U", "L"]);
    }

    #[test]
    fn bad_layouts_are_refused_by_name() {
        let mut l = Layout::paper();
        l.groups[1].regions[0].name = "R1".into();
        assert!(l.validate().unwrap_err().contains("\"R1\" appears twice"));
        let mut l = Layout::paper();
        l.groups[0].regions.clear();
        assert!(l
            .validate()
            .unwrap_err()
            .contains("group \"U\" has no regions"));
        let mut l = Layout::paper();
        l.groups[0].regions[0].points[0].x_mm = f64::NAN;
        assert!(l.validate().unwrap_err().contains("R1.1"));
        let mut l = Layout::paper();
        l.groups[0].name = "U,1".into();
        assert!(l.validate().is_err());
        assert!(Layout::from_shape(&[]).validate().is_err());
        assert!(Layout::from_shape(&[17]).validate().is_err());
    }

    #[cfg(feature = "formats")]
    #[test]
    fn toml_round_trip_and_errors() {
        let l = Layout::paper();
        assert_eq!(Layout::from_toml_str(&l.to_toml_string()).unwrap(), l);
        let text = "name = \"x\"\n[[groups]]\nname = \"U\"\n[[groups.regions]]\nname = \"A\"\npoints = [{ name = \"A1\", x_mm = 1.0, y_mm = 2.0, z = 1 }]\n";
        let err = Layout::from_toml_str(text).unwrap_err();
        assert!(err.contains('z') && err.contains("line"), "{err}");
    }
}
