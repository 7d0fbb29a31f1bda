//! `ImageCore`: a rendered image held for Python, with the CLI's outputs: the BLAKE3 hash
//! `kugel render` prints, the RGBA f32 EXR and the 8-bit sRGB PNG, written atomically by
//! the same library functions (`kugel_shared::image`), and numpy copies of its channels.

use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3};
use pyo3::exceptions::{PyFileNotFoundError, PyIsADirectoryError, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use kugel_shared::image::Image;

#[pyclass(module = "kugel._kugel", frozen)]
pub struct ImageCore {
    image: Image,
}

impl ImageCore {
    pub fn new(image: Image) -> ImageCore {
        ImageCore { image }
    }
}

fn os_error(e: impl std::fmt::Display) -> PyErr {
    PyOSError::new_err(e.to_string())
}

#[pymethods]
impl ImageCore {
    #[getter]
    fn width(&self) -> u32 {
        self.image.width
    }

    #[getter]
    fn height(&self) -> u32 {
        self.image.height
    }

    /// `(H, W, 4)` float32: linear RGB and alpha `= 1 − mean T(0, ∞)` (MODEL.md §7), the
    /// EXR's values.
    fn rgba<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f32>> {
        let (w, h) = (self.image.width as usize, self.image.height as usize);
        let v: Vec<f32> = py.detach(|| self.image.pixels.iter().flat_map(|p| p.rgba).collect());
        Array3::from_shape_vec((h, w, 4), v)
            .expect("an image holds width x height pixels")
            .into_pyarray(py)
    }

    /// `(H, W)` float64: each pixel's error bound, radiance units (largest channel).
    fn error_bound<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let (w, h) = (self.image.width as usize, self.image.height as usize);
        let v: Vec<f64> = py.detach(|| self.image.pixels.iter().map(|p| p.error as f64).collect());
        Array2::from_shape_vec((h, w), v)
            .expect("an image holds width x height pixels")
            .into_pyarray(py)
    }

    /// The image's BLAKE3 hash (hex), as `kugel render` prints it.
    fn hash(&self, py: Python<'_>) -> String {
        py.detach(|| self.image.hash().to_hex().to_string())
    }

    /// The largest error bound, radiance units.
    fn max_error(&self) -> f32 {
        self.image.max_error()
    }

    /// Write the RGBA f32 linear OpenEXR, atomically (a temporary file, then a rename).
    fn write_exr(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        check_output(&path)?;
        py.detach(|| self.image.write_exr(&path)).map_err(os_error)
    }

    /// Write the 8-bit sRGB PNG preview, atomically.
    fn write_png(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        check_output(&path)?;
        py.detach(|| self.image.write_png(&path)).map_err(os_error)
    }

    /// Write the EXR and, if given, the PNG, each atomically, once both paths are checked
    /// and differ: a bad PNG path leaves nothing written, and the PNG never replaces the
    /// EXR it was meant to sit beside.
    #[pyo3(signature = (exr, png=None))]
    fn save(&self, py: Python<'_>, exr: PathBuf, png: Option<PathBuf>) -> PyResult<()> {
        check_output(&exr)?;
        if let Some(p) = &png {
            check_output(p)?;
            let absolute = |q: &std::path::Path| std::path::absolute(q).unwrap_or_else(|_| q.to_owned());
            if absolute(p) == absolute(&exr) {
                return Err(PyValueError::new_err(format!(
                    "the EXR and the PNG would both be written to {}; give the PNG another path (png=...) or png=False",
                    p.display()
                )));
            }
        }
        py.detach(|| {
            self.image.write_exr(&exr)?;
            match &png {
                Some(p) => self.image.write_png(p),
                None => Ok(()),
            }
        })
        .map_err(os_error)
    }

    /// The PNG preview's bytes (for Jupyter's `_repr_png_`): the file `write_png` writes.
    fn png_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = py
            .detach(|| -> Result<Vec<u8>, String> {
                let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
                let path = dir.path().join("preview.png");
                self.image.write_png(&path).map_err(|e| e.to_string())?;
                std::fs::read(&path).map_err(|e| e.to_string())
            })
            .map_err(os_error)?;
        Ok(PyBytes::new(py, &bytes))
    }
}

/// An output path that cannot be written (its folder missing or read-only, a folder or a
/// device in its place) is refused before anything is written.
fn check_output(path: &std::path::Path) -> PyResult<()> {
    use kugel_shared::image::{in_the_way, output_folder, InTheWay};
    kugel_coordinator::outputs::check_output_path(path, "the output path").map_err(|e| {
        let text = kugel_shared::api::error_text(e.as_ref());
        if in_the_way(path) == Some(InTheWay::Folder) {
            PyIsADirectoryError::new_err(text)
        } else if !output_folder(path).is_dir() {
            PyFileNotFoundError::new_err(text)
        } else {
            PyOSError::new_err(text)
        }
    })
}
