//! numpy arrays in: `centers`, `radii`, `colors`, `opacities` read in place (no copy of
//! what numpy holds) and written once into the `Vec<Particle>` the renderer takes, with
//! every value checked as the scene file's particles are (`scene::validate_particle`):
//! finite centres, `radius > 0`, colours `>= 0`, `Θ ∈ [0, 1]` (MODEL.md §1).
//!
//! A bad value is a `ValueError` that names the argument and the particle index; a wrong
//! dtype, shape or length names the argument and what it must be.

use numpy::ndarray::{ArrayView1, ArrayView2};
use numpy::{PyArrayDescrMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use kugel_shared::scene::Particle;

/// A per-particle `[x, y, z]` argument: an `(N, 3)` array or one value for all.
pub enum Vec3Input<'py> {
    F64(PyReadonlyArray2<'py, f64>),
    F32(PyReadonlyArray2<'py, f32>),
    One([f64; 3]),
}

/// A per-particle scalar argument: an `(N,)` array or one value for all.
pub enum ScalarInput<'py> {
    F64(PyReadonlyArray1<'py, f64>),
    F32(PyReadonlyArray1<'py, f32>),
    One(f64),
}

/// Views of the inputs that may cross into a thread without the GIL.
enum Vec3View<'a> {
    F64(ArrayView2<'a, f64>),
    F32(ArrayView2<'a, f32>),
    One([f64; 3]),
}

enum ScalarView<'a> {
    F64(ArrayView1<'a, f64>),
    F32(ArrayView1<'a, f32>),
    One(f64),
}

impl Vec3View<'_> {
    #[inline]
    fn get(&self, i: usize) -> [f64; 3] {
        match self {
            Vec3View::F64(a) => [a[[i, 0]], a[[i, 1]], a[[i, 2]]],
            Vec3View::F32(a) => [a[[i, 0]] as f64, a[[i, 1]] as f64, a[[i, 2]] as f64],
            Vec3View::One(v) => *v,
        }
    }
}

impl ScalarView<'_> {
    #[inline]
    fn get(&self, i: usize) -> f64 {
        match self {
            ScalarView::F64(a) => a[i],
            ScalarView::F32(a) => a[i] as f64,
            ScalarView::One(v) => *v,
        }
    }
}

fn dtype_name(a: &Bound<'_, PyUntypedArray>) -> String {
    a.dtype().to_string()
}

/// Which float type an array holds; any other is an error naming `name`.
fn float_kind(name: &str, a: &Bound<'_, PyUntypedArray>) -> PyResult<bool> {
    let dt = a.dtype();
    let py = a.py();
    if dt.is_equiv_to(&numpy::dtype::<f64>(py)) {
        Ok(true)
    } else if dt.is_equiv_to(&numpy::dtype::<f32>(py)) {
        Ok(false)
    } else {
        Err(PyValueError::new_err(format!(
            "{name} must be a float64 or float32 array, got dtype {}",
            dtype_name(a)
        )))
    }
}

/// `centers` (required `(N, 3)`) or `colors` (`(N, 3)` or `(3,)`, one colour for all).
pub fn vec3_input<'py>(name: &str, obj: &Bound<'py, PyAny>, allow_one: bool) -> PyResult<Vec3Input<'py>> {
    let a = obj
        .cast::<PyUntypedArray>()
        .map_err(|_| PyValueError::new_err(format!("{name} must be a numpy array, got {}", type_name(obj))))?;
    let is_f64 = float_kind(name, a)?;
    let shape = a.shape().to_vec();
    match shape.as_slice() {
        [_, 3] => Ok(if is_f64 {
            Vec3Input::F64(obj.extract()?)
        } else {
            Vec3Input::F32(obj.extract()?)
        }),
        [3] if allow_one => {
            let v: Vec<f64> = if is_f64 {
                obj.extract::<PyReadonlyArray1<f64>>()?.as_array().to_vec()
            } else {
                obj.extract::<PyReadonlyArray1<f32>>()?
                    .as_array()
                    .iter()
                    .map(|&x| x as f64)
                    .collect()
            };
            Ok(Vec3Input::One([v[0], v[1], v[2]]))
        }
        _ => Err(PyValueError::new_err(format!(
            "{name} must have shape (N, 3){}, got {shape:?}",
            if allow_one { " or (3,)" } else { "" }
        ))),
    }
}

/// `radii` or `opacities`: `(N,)` or a 0-dimensional array (one value for all).
pub fn scalar_input<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<ScalarInput<'py>> {
    let a = obj
        .cast::<PyUntypedArray>()
        .map_err(|_| PyValueError::new_err(format!("{name} must be a numpy array, got {}", type_name(obj))))?;
    let is_f64 = float_kind(name, a)?;
    match a.shape() {
        [] => {
            let v: f64 = obj.call_method0("item")?.extract()?;
            Ok(ScalarInput::One(v))
        }
        [_] => Ok(if is_f64 {
            ScalarInput::F64(obj.extract()?)
        } else {
            ScalarInput::F32(obj.extract()?)
        }),
        s => Err(PyValueError::new_err(format!(
            "{name} must have shape (N,) or be a scalar, got {s:?}"
        ))),
    }
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "?".into())
}

fn vec3_view<'a>(v: &'a Vec3Input<'_>) -> (Vec3View<'a>, Option<usize>) {
    match v {
        Vec3Input::F64(a) => (Vec3View::F64(a.as_array()), Some(a.as_array().nrows())),
        Vec3Input::F32(a) => (Vec3View::F32(a.as_array()), Some(a.as_array().nrows())),
        Vec3Input::One(x) => (Vec3View::One(*x), None),
    }
}

fn scalar_view<'a>(v: &'a ScalarInput<'_>) -> (ScalarView<'a>, Option<usize>) {
    match v {
        ScalarInput::F64(a) => (ScalarView::F64(a.as_array()), Some(a.as_array().len())),
        ScalarInput::F32(a) => (ScalarView::F32(a.as_array()), Some(a.as_array().len())),
        ScalarInput::One(x) => (ScalarView::One(*x), None),
    }
}

/// The particles, checked, in input order (the order is the tie-breaker of MODEL.md §8).
/// Runs without the GIL: the arrays stay borrowed (read-only) for the whole call.
pub fn particles(
    py: Python<'_>,
    centers: &Vec3Input<'_>,
    radii: &ScalarInput<'_>,
    colors: &Vec3Input<'_>,
    opacities: &ScalarInput<'_>,
) -> PyResult<Vec<Particle>> {
    let (c, n) = vec3_view(centers);
    let n = n.expect("centers is always an (N, 3) array");
    let (r, nr) = scalar_view(radii);
    let (k, nk) = vec3_view(colors);
    let (o, no) = scalar_view(opacities);
    for (name, len, what) in [
        ("radii", nr, "one radius per particle or a scalar"),
        (
            "colors",
            nk,
            "one colour per particle, shape (N, 3), or one colour, shape (3,)",
        ),
        ("opacities", no, "one opacity per particle or a scalar"),
    ] {
        if let Some(len) = len {
            if len != n {
                return Err(PyValueError::new_err(format!(
                    "{name} has {len} entries but centers has {n} particles: give {what}"
                )));
            }
        }
    }
    // A scalar's error is one message for all particles; an array's names the index.
    let at = |name: &str, per_particle: bool, i: usize| {
        if per_particle {
            format!("{name}[{i}] (particle {i})")
        } else {
            name.to_owned()
        }
    };
    let (r_arr, k_arr, o_arr) = (nr.is_some(), nk.is_some(), no.is_some());
    py.detach(|| {
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let p = Particle {
                center: c.get(i),
                radius: r.get(i),
                color: k.get(i),
                opacity: o.get(i),
            };
            // The checks of `scene::validate_particle`, each naming its argument.
            if !p.center.iter().all(|x| x.is_finite()) {
                return Err(format!("{} must be finite, got {:?}", at("centers", true, i), p.center));
            }
            if !(p.radius > 0.0 && p.radius.is_finite()) {
                return Err(format!(
                    "{} must be finite and > 0, got {}",
                    at("radii", r_arr, i),
                    p.radius
                ));
            }
            if !p.color.iter().all(|x| x.is_finite() && *x >= 0.0) {
                return Err(format!(
                    "{} must be finite and >= 0 in every channel, got {:?}",
                    at("colors", k_arr, i),
                    p.color
                ));
            }
            if !(0.0..=1.0).contains(&p.opacity) {
                return Err(format!(
                    "{} must be in [0, 1], got {}",
                    at("opacities", o_arr, i),
                    p.opacity
                ));
            }
            // And the rest of the file's rules: the representable range of centres and
            // radii, the largest colour.
            kugel_shared::scene::validate_particle(&p).map_err(|m| format!("particle {i}: {m}"))?;
            out.push(p);
        }
        Ok(out)
    })
    .map_err(PyValueError::new_err)
}
