//! The scene's content hash, computed as the particles stream past.

use super::*;

/// The scene's content hash, fed with particles batch by batch, so that a scene can be
/// hashed while it streams past (the coordinator never holds the particles):
///
/// `BLAKE3("kugel-scene-v2\0" ‖ len(H) ‖ H ‖ P_0 ‖ … ‖ P_{n−1} ‖ n)`, where `H` is the
/// postcard encoding of `(image, camera, lights)`, each `P_i` is the particle's seven
/// f64 (centre, radius, colour, opacity) little-endian, and lengths are u64
/// little-endian. The count comes last because a stream knows it only at its end.
pub struct ContentHasher {
    hasher: blake3::Hasher,
    staged: Vec<u8>,
    count: u64,
}

/// Bytes of the staging buffer: big updates keep BLAKE3 on its SIMD path.
const STAGE: usize = 64 << 10;

impl ContentHasher {
    pub fn new(image: &ImageSpec, camera: &CameraSpec, lights: &[Light]) -> ContentHasher {
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"kugel-scene-v2\0");
        // `[render]` is not part of the scene's identity: settings are recorded on their own.
        let header = postcard::to_stdvec(&(image, camera, lights))
            .expect("postcard encodes plain structs into a Vec without failing");
        hasher.update(&(header.len() as u64).to_le_bytes());
        hasher.update(&header);
        ContentHasher {
            hasher,
            staged: Vec::with_capacity(STAGE),
            count: 0,
        }
    }

    /// Add the next particles, in scene order.
    pub fn update(&mut self, particles: &[Particle]) {
        for p in particles {
            for v in p.center.iter().chain([&p.radius]).chain(&p.color).chain([&p.opacity]) {
                self.staged.extend_from_slice(&v.to_le_bytes());
            }
            if self.staged.len() + 56 > STAGE {
                self.hasher.update(&self.staged);
                self.staged.clear();
            }
        }
        self.count += particles.len() as u64;
    }

    /// Particles hashed so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn finalize(mut self) -> blake3::Hash {
        self.hasher.update(&self.staged);
        self.hasher.update(&self.count.to_le_bytes());
        self.hasher.finalize()
    }
}
