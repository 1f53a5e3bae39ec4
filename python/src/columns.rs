//! A batch's answers as the columns `Localizer.localize` returns, and the
//! port layout as a dict: named from the model's layout.

use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rlcnn::core::layout::Layout;
use rlcnn::Scored;

/// A batch's answers as plain columns (made without the GIL).
pub(crate) struct Columns {
    p_upper: Vec<f32>,
    half: Vec<String>,
    /// Leaf probabilities per window: `leaf_width` each.
    leaf: Vec<f32>,
    leaf_width: usize,
    region: Vec<i64>,
    p_region: Vec<f32>,
    group: Vec<i64>,
    p_group: Vec<f32>,
    region_name: Vec<String>,
    reason: Vec<String>,
    /// The paper's layout keeps its one-letter `half` strings' dtype.
    paper: bool,
}

impl Columns {
    /// The columns of `answers`, named from `layout`: `leaf_width` is its
    /// largest group's region count (NaN past a smaller group's).
    pub(crate) fn of(answers: &[Scored], layout: &Layout) -> Self {
        let n = answers.len();
        let leaf_width = layout.shape().into_iter().max().unwrap_or(0);
        let (groups, regions) = (layout.group_names(), layout.region_names());
        let mut c = Columns {
            p_upper: Vec::with_capacity(n),
            half: Vec::with_capacity(n),
            leaf: Vec::with_capacity(n * leaf_width),
            leaf_width,
            region: Vec::with_capacity(n),
            p_region: Vec::with_capacity(n),
            group: Vec::with_capacity(n),
            p_group: Vec::with_capacity(n),
            region_name: Vec::with_capacity(n),
            reason: Vec::with_capacity(n),
            paper: *layout == Layout::paper(),
        };
        for answer in answers {
            match answer {
                Ok(l) => {
                    c.p_upper.push(l.p_upper);
                    c.half
                        .push(groups.get(l.group).copied().unwrap_or_default().to_string());
                    c.leaf.extend(
                        (0..leaf_width).map(|k| l.p_leaf.get(k).copied().unwrap_or(f32::NAN)),
                    );
                    c.region.push(l.region.index() as i64);
                    c.p_region.push(l.p_region);
                    c.group.push(l.group as i64);
                    c.p_group.push(l.p_group());
                    c.region_name.push(
                        regions
                            .get(l.region.index())
                            .copied()
                            .unwrap_or_default()
                            .to_string(),
                    );
                    c.reason.push(String::new());
                }
                Err(r) => {
                    c.p_upper.push(f32::NAN);
                    c.half.push(String::new());
                    c.leaf.extend(std::iter::repeat_n(f32::NAN, leaf_width));
                    c.region.push(-1);
                    c.p_region.push(f32::NAN);
                    c.group.push(-1);
                    c.p_group.push(f32::NAN);
                    c.region_name.push(String::new());
                    c.reason.push(r.to_string());
                }
            }
        }
        c
    }

    /// The dict `localize` returns; for one window, scalars and a
    /// [`leaf_width`] array.
    pub(crate) fn into_dict(self, py: Python<'_>, single: bool) -> PyResult<Bound<'_, PyDict>> {
        let n = self.region.len();
        let dict = PyDict::new(py);
        if single {
            dict.set_item("p_upper", self.p_upper[0])?;
            dict.set_item("half", &self.half[0])?;
            dict.set_item(
                "leaf_probs",
                PyArray1::from_slice(py, &self.leaf[..self.leaf_width]),
            )?;
            dict.set_item("region", self.region[0])?;
            dict.set_item("p_region", self.p_region[0])?;
            dict.set_item("group", self.group[0])?;
            dict.set_item("group_name", &self.half[0])?;
            dict.set_item("p_group", self.p_group[0])?;
            dict.set_item("region_name", &self.region_name[0])?;
            dict.set_item("reason", &self.reason[0])?;
            return Ok(dict);
        }
        let numpy = py.import("numpy")?;
        let strings = |values: Vec<String>, dtype: &str| -> PyResult<Bound<'_, PyAny>> {
            numpy.call_method1("array", (PyList::new(py, values)?, dtype))
        };
        let half_dtype = if self.paper { "U1" } else { "U" };
        dict.set_item("p_upper", PyArray1::from_vec(py, self.p_upper))?;
        dict.set_item("half", strings(self.half.clone(), half_dtype)?)?;
        dict.set_item(
            "leaf_probs",
            PyArray1::from_vec(py, self.leaf).reshape([n, self.leaf_width])?,
        )?;
        dict.set_item("region", PyArray1::from_vec(py, self.region))?;
        dict.set_item("p_region", PyArray1::from_vec(py, self.p_region))?;
        dict.set_item("group", PyArray1::from_vec(py, self.group))?;
        dict.set_item("group_name", strings(self.half, "U")?)?;
        dict.set_item("p_group", PyArray1::from_vec(py, self.p_group))?;
        dict.set_item("region_name", strings(self.region_name, "U")?)?;
        dict.set_item("reason", strings(self.reason, "U")?)?;
        Ok(dict)
    }
}

/// The layout as a dict: `name`, `groups` (each `{"name", "regions"}`),
/// `group_names`, `region_names` (global order: an answer's `region`
/// indexes it) and `shape` (regions per group).
pub(crate) fn layout_dict<'py>(py: Python<'py>, layout: &Layout) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    dict.set_item("name", &layout.name)?;
    let groups = PyList::empty(py);
    for g in &layout.groups {
        let group = PyDict::new(py);
        group.set_item("name", &g.name)?;
        let regions: Vec<&str> = g.regions.iter().map(|r| r.name.as_str()).collect();
        group.set_item("regions", regions)?;
        groups.append(group)?;
    }
    dict.set_item("groups", groups)?;
    dict.set_item("group_names", layout.group_names())?;
    dict.set_item("region_names", layout.region_names())?;
    dict.set_item("shape", layout.shape())?;
    Ok(dict)
}
