//! The scene's wire format, also the journal's copy of the scene.

use serde::{Deserialize, Serialize};

use crate::frame::ProtocolError;

/// The scene as it travels and as journals store it: postcard of plain structs. (The
/// scene file's `Light` is an internally tagged enum, which only self-describing formats
/// can decode, so lights travel as [`WireLight`].) The `[render]` table is not sent:
/// settings travel on their own in [`JobInfo`].
#[derive(Serialize, Deserialize)]
struct WireScene {
    image: kugel_shared::scene::ImageSpec,
    camera: kugel_shared::scene::CameraSpec,
    lights: Vec<WireLight>,
    particles: Vec<kugel_shared::scene::Particle>,
}

#[derive(Serialize, Deserialize)]
enum WireLight {
    Directional { direction: [f64; 3], intensity: [f64; 3] },
    Point { position: [f64; 3], intensity: [f64; 3] },
}

/// Encode a validated scene for the wire (lossless: `Scene::content_hash` survives).
pub fn encode_scene(scene: &kugel_shared::Scene) -> Vec<u8> {
    use kugel_shared::scene::Light;
    let wire = WireScene {
        image: scene.image.clone(),
        camera: scene.camera.clone(),
        lights: scene
            .lights
            .iter()
            .map(|l| match *l {
                Light::Directional { direction, intensity } => WireLight::Directional { direction, intensity },
                Light::Point { position, intensity } => WireLight::Point { position, intensity },
            })
            .collect(),
        particles: scene.particles.clone(),
    };
    postcard::to_stdvec(&wire).expect("postcard encodes plain structs into a Vec")
}

/// Decode [`encode_scene`]'s bytes. The caller checks `content_hash` against the job's.
pub fn decode_scene(bytes: &[u8]) -> Result<kugel_shared::Scene, ProtocolError> {
    use kugel_shared::scene::Light;
    let w: WireScene = postcard::from_bytes(bytes).map_err(|e| ProtocolError::Decode(format!("scene: {e}")))?;
    Ok(kugel_shared::Scene {
        image: w.image,
        camera: w.camera,
        lights: w
            .lights
            .into_iter()
            .map(|l| match l {
                WireLight::Directional { direction, intensity } => Light::Directional { direction, intensity },
                WireLight::Point { position, intensity } => Light::Point { position, intensity },
            })
            .collect(),
        particles: w.particles,
        render: Default::default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_round_trip_with_their_hash() {
        let text = r#"
            [image]
            width = 8
            height = 4
            [camera]
            eye = [0.0, 0.1, 5.0]
            look_at = [0.0, 0.0, 0.0]
            fov_y_deg = 40.0
            [[light]]
            kind = "point"
            position = [1.0, 2.0, 3.0]
            [[light]]
            kind = "directional"
            direction = [0.0, -1.0, 0.0]
            [[particle]]
            center = [0.1, 0.2, 0.3]
            radius = 0.7
            color = [0.3, 0.2, 0.1]
            opacity = 0.5
        "#;
        let s = kugel_shared::Scene::from_toml_str(text, std::path::Path::new("t.toml"), std::path::Path::new("."))
            .unwrap();
        let back = decode_scene(&encode_scene(&s)).unwrap();
        assert_eq!(back.content_hash(), s.content_hash());
        assert_eq!(
            (back.lights.clone(), back.particles.clone()),
            (s.lights.clone(), s.particles.clone())
        );
        assert!(decode_scene(&[1, 2, 3]).is_err());
    }
}
