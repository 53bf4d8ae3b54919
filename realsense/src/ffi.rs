//! The C declarations this crate uses, transcribed from librealsense's headers
//! (`include/librealsense2/rs.h`, `h/rs_types.h`, `h/rs_context.h`, `h/rs_device.h`,
//! `h/rs_pipeline.h`, `h/rs_frame.h`, `h/rs_sensor.h`, `h/rs_processing.h`), and the table of
//! function pointers resolved from the loaded library.
//!
//! Enum values are the headers' positions; the crate's tests check each one against the
//! library's own `rs2_*_to_string`, so a renumbering would be caught.

use std::ffi::{c_char, c_double, c_float, c_int, c_uint, c_void};

macro_rules! opaque {
    ($($name:ident),* $(,)?) => {$(
        #[repr(C)]
        pub struct $name {
            _private: [u8; 0],
        }
    )*};
}

opaque!(
    Rs2Error,
    Rs2Context,
    Rs2DeviceList,
    Rs2Device,
    Rs2SensorList,
    Rs2Sensor,
    Rs2Pipeline,
    Rs2Config,
    Rs2PipelineProfile,
    Rs2Frame,
    Rs2StreamProfile,
    Rs2ProcessingBlock,
    Rs2FrameQueue,
);

/// `rs2_stream` (rs_sensor.h).
pub const RS2_STREAM_DEPTH: c_int = 1;
pub const RS2_STREAM_COLOR: c_int = 2;
/// `rs2_format` (rs_sensor.h).
pub const RS2_FORMAT_Z16: c_int = 1;
pub const RS2_FORMAT_RGB8: c_int = 5;
/// `rs2_camera_info` (rs_sensor.h).
pub const RS2_CAMERA_INFO_NAME: c_int = 0;
pub const RS2_CAMERA_INFO_SERIAL_NUMBER: c_int = 1;
/// `rs2_extension` (rs_types.h).
pub const RS2_EXTENSION_DEPTH_SENSOR: c_int = 7;

/// `rs2_intrinsics` (rs_types.h).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct Rs2Intrinsics {
    pub width: c_int,
    pub height: c_int,
    pub ppx: c_float,
    pub ppy: c_float,
    pub fx: c_float,
    pub fy: c_float,
    /// `rs2_distortion`.
    pub model: c_int,
    pub coeffs: [c_float; 5],
}

type E = *mut *mut Rs2Error;

/// Declares the table and the loader that fills it, one symbol per field.
macro_rules! api {
    ($($name:ident: fn($($arg:ty),*) $(-> $ret:ty)?;)*) => {
        /// Function pointers into the loaded library, valid while the library stays loaded.
        #[allow(non_snake_case, clippy::struct_field_names)]
        pub struct Api {
            $(pub $name: unsafe extern "C" fn($($arg),*) $(-> $ret)?,)*
        }

        impl Api {
            /// Resolves every symbol, or names the first one missing.
            ///
            /// # Safety
            /// `lib` must be librealsense2 (2.x), whose symbols have the signatures above, and
            /// must outlive the returned table.
            pub unsafe fn resolve(
                lib: &libloading::os::unix::Library,
            ) -> Result<Self, (&'static str, libloading::Error)> {
                Ok(Self {
                    $($name: {
                        let name = stringify!($name);
                        // SAFETY: the caller vouches that the symbol has this signature
                        // (transcribed from the headers); the pointer is copied out, and the
                        // caller keeps the library loaded as long as the table lives.
                        let sym = unsafe {
                            lib.get::<unsafe extern "C" fn($($arg),*) $(-> $ret)?>(
                                concat!(stringify!($name), "\0").as_bytes(),
                            )
                        };
                        *sym.map_err(|e| (name, e))?
                    },)*
                })
            }
        }
    };
}

api! {
    rs2_get_api_version: fn(E) -> c_int;
    rs2_get_error_message: fn(*const Rs2Error) -> *const c_char;
    rs2_free_error: fn(*mut Rs2Error);
    rs2_stream_to_string: fn(c_int) -> *const c_char;
    rs2_format_to_string: fn(c_int) -> *const c_char;
    rs2_camera_info_to_string: fn(c_int) -> *const c_char;
    rs2_extension_type_to_string: fn(c_int) -> *const c_char;

    rs2_create_context: fn(c_int, E) -> *mut Rs2Context;
    rs2_delete_context: fn(*mut Rs2Context);
    rs2_query_devices: fn(*const Rs2Context, E) -> *mut Rs2DeviceList;
    rs2_get_device_count: fn(*const Rs2DeviceList, E) -> c_int;
    rs2_delete_device_list: fn(*mut Rs2DeviceList);
    rs2_create_device: fn(*const Rs2DeviceList, c_int, E) -> *mut Rs2Device;
    rs2_delete_device: fn(*mut Rs2Device);
    rs2_supports_device_info: fn(*const Rs2Device, c_int, E) -> c_int;
    rs2_get_device_info: fn(*const Rs2Device, c_int, E) -> *const c_char;

    rs2_query_sensors: fn(*const Rs2Device, E) -> *mut Rs2SensorList;
    rs2_get_sensors_count: fn(*const Rs2SensorList, E) -> c_int;
    rs2_delete_sensor_list: fn(*mut Rs2SensorList);
    rs2_create_sensor: fn(*const Rs2SensorList, c_int, E) -> *mut Rs2Sensor;
    rs2_delete_sensor: fn(*mut Rs2Sensor);
    rs2_is_sensor_extendable_to: fn(*const Rs2Sensor, c_int, E) -> c_int;
    rs2_get_depth_scale: fn(*mut Rs2Sensor, E) -> c_float;

    rs2_create_config: fn(E) -> *mut Rs2Config;
    rs2_delete_config: fn(*mut Rs2Config);
    rs2_config_enable_stream: fn(*mut Rs2Config, c_int, c_int, c_int, c_int, c_int, c_int, E);
    rs2_config_enable_device: fn(*mut Rs2Config, *const c_char, E);
    rs2_create_pipeline: fn(*mut Rs2Context, E) -> *mut Rs2Pipeline;
    rs2_delete_pipeline: fn(*mut Rs2Pipeline);
    rs2_pipeline_start_with_config: fn(*mut Rs2Pipeline, *mut Rs2Config, E) -> *mut Rs2PipelineProfile;
    rs2_pipeline_stop: fn(*mut Rs2Pipeline, E);
    rs2_pipeline_try_wait_for_frames: fn(*mut Rs2Pipeline, *mut *mut Rs2Frame, c_uint, E) -> c_int;
    rs2_pipeline_profile_get_device: fn(*mut Rs2PipelineProfile, E) -> *mut Rs2Device;
    rs2_delete_pipeline_profile: fn(*mut Rs2PipelineProfile);

    rs2_embedded_frames_count: fn(*mut Rs2Frame, E) -> c_int;
    rs2_extract_frame: fn(*mut Rs2Frame, c_int, E) -> *mut Rs2Frame;
    rs2_release_frame: fn(*mut Rs2Frame);
    rs2_get_frame_data: fn(*const Rs2Frame, E) -> *const c_void;
    rs2_get_frame_data_size: fn(*const Rs2Frame, E) -> c_int;
    rs2_get_frame_width: fn(*const Rs2Frame, E) -> c_int;
    rs2_get_frame_height: fn(*const Rs2Frame, E) -> c_int;
    rs2_get_frame_stride_in_bytes: fn(*const Rs2Frame, E) -> c_int;
    rs2_get_frame_timestamp: fn(*const Rs2Frame, E) -> c_double;
    rs2_get_frame_stream_profile: fn(*const Rs2Frame, E) -> *const Rs2StreamProfile;
    rs2_get_stream_profile_data: fn(*const Rs2StreamProfile, *mut c_int, *mut c_int, *mut c_int, *mut c_int, *mut c_int, E);
    rs2_get_video_stream_intrinsics: fn(*const Rs2StreamProfile, *mut Rs2Intrinsics, E);

    rs2_create_align: fn(c_int, E) -> *mut Rs2ProcessingBlock;
    rs2_delete_processing_block: fn(*mut Rs2ProcessingBlock);
    rs2_create_frame_queue: fn(c_int, E) -> *mut Rs2FrameQueue;
    rs2_delete_frame_queue: fn(*mut Rs2FrameQueue);
    rs2_start_processing_queue: fn(*mut Rs2ProcessingBlock, *mut Rs2FrameQueue, E);
    rs2_process_frame: fn(*mut Rs2ProcessingBlock, *mut Rs2Frame, E);
    rs2_poll_for_frame: fn(*mut Rs2FrameQueue, *mut *mut Rs2Frame, E) -> c_int;
}
