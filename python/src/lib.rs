//! The native part of the `kugel` Python package (`kugel._kugel`): scenes from scene
//! files, numpy arrays or particle files; renders and probes with the GIL released. The
//! public API, its documentation and the adapters are Python (`python/kugel/`); the
//! stubs of this module are `python/kugel/_kugel.pyi`.

// Python's keyword arguments map one to one onto these functions' parameters.
#![allow(clippy::too_many_arguments)]

mod arrays;
mod image;
mod run;
mod scene;
mod workers;

use pyo3::prelude::*;

/// An element of the table the particle formats use (`shared/src/formats/elements.rs`):
/// `(van der Waals radius in ångström, linear RGB colour)`, or `None` for a symbol that
/// is not in it. Case and surrounding whitespace are ignored.
#[pyfunction]
fn element(symbol: &str) -> Option<(f64, [f64; 3])> {
    kugel_shared::formats::elements::lookup(symbol).map(|e| (e.vdw_radius, e.color_linear()))
}

#[pymodule]
fn _kugel(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<scene::SceneCore>()?;
    m.add_class::<image::ImageCore>()?;
    m.add_class::<run::Rendered>()?;
    m.add_function(wrap_pyfunction!(run::render, m)?)?;
    m.add_function(wrap_pyfunction!(run::probe, m)?)?;
    m.add_function(wrap_pyfunction!(element, m)?)?;
    m.add("RENDERER_VERSION", kugel_shared::RENDERER_VERSION)?;
    Ok(())
}
