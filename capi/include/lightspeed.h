/*
 * lightspeed C API: denoise 1-spp path-traced frames held in caller-owned buffers.
 *
 * Link with liblightspeed_c (cargo build --release -p lightspeed-c: target/release/).
 * Modelled on Intel Open Image Denoise's API: a denoiser is created once from a model, each
 * call denoises a batch of frames whose passes the caller lays out with byte strides, and the
 * last error of the calling thread is read as a string. No Rust panic crosses this boundary:
 * it is caught and returned as LS_ERROR_INTERNAL.
 *
 * Buffers are linear float32, as Cycles renders them: color (3 channels, radiance), albedo
 * (3: Diffuse Color + Glossy Color), normal (3, world space), roughness (3: Glossy Direct +
 * Glossy Indirect, or 1: a Roughness AOV for models with the roughness_aov feature), depth
 * (1, distance). Pass those the model's features name (ls_denoiser_features); the others may
 * be NULL. The output (3 channels) is written only once the whole batch has run.
 */
#ifndef LIGHTSPEED_H
#define LIGHTSPEED_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum LsStatus {
  LS_OK = 0,
  /* bad input: a NULL or misaligned pointer, a stride too small, a buffer the model needs
     and did not get, an unknown runtime or precision, a model file that is not lightspeed's */
  LS_ERROR_INVALID_ARGUMENT = 1,
  /* the runtime or precision cannot run here (a missing library, no bf16 units) */
  LS_ERROR_UNSUPPORTED = 2,
  /* a bug (a caught panic included) */
  LS_ERROR_INTERNAL = 3
} LsStatus;

/* One pass of a batch: element (frame i, row y, column x, channel c) is the float at
   (char *)data + i * image_byte_stride + y * row_byte_stride + x * pixel_byte_stride
   + c * sizeof(float). A stride of 0 means packed: pixel = channels * 4, row = width * pixel,
   image = height * row. Strides must be multiples of 4. */
typedef struct LsImage {
  float *data;
  size_t channels;
  size_t pixel_byte_stride;
  size_t row_byte_stride;
  size_t image_byte_stride;
} LsImage;

typedef struct LsDenoiser LsDenoiser;

/* A denoiser for `model` (an ONNX file from `lightspeed export-onnx` or a training folder;
   NULL: the built-in default model, its calibrated int8 file at "int8") on `runtime`
   ("tract", "ort", "candle" or "openvino"; NULL: "tract") at `precision` ("fp32", "fp16",
   "bf16", "int8"; NULL: the file's own) with `threads` threads (0: every core). NULL on
   failure (see ls_last_error). One denoiser may be called from several threads at once. */
LsDenoiser *ls_denoiser_new(const char *model, const char *runtime, const char *precision,
                            unsigned threads);

/* The model's input features, comma-separated in channel order (e.g.
   "rgb,albedo,roughness,normal"; names only, whether the model was trained on noisy or clean
   aux buffers), written NUL-terminated into buf (at most len bytes).
   Returns the length the full string needs, without the NUL. */
size_t ls_denoiser_features(const LsDenoiser *denoiser, char *buf, size_t len);

/* Denoise `frames` frames of height x width pixels. albedo, normal, roughness and depth may
   be NULL (or have a NULL data) when the model does not need them. */
LsStatus ls_denoise(LsDenoiser *denoiser, size_t frames, size_t height, size_t width,
                    const LsImage *color, const LsImage *albedo, const LsImage *normal,
                    const LsImage *roughness, const LsImage *depth, const LsImage *output);

/* The state of one camera path, for its frames denoised one by one in order. */
typedef struct LsSequence LsSequence;

/* A new camera path (free it with ls_sequence_free). */
LsSequence *ls_sequence_new(void);

/* Denoise the next frame of the path (one frame of height x width pixels, the passes as for
   ls_denoise) and carry the state: a recurrent model is given the previous output warped into
   this frame (from depth and the two cameras) and where that is valid, as it was trained; a
   per-frame model's output is blended with the previous one, warped (temporal accumulation,
   20 % new frame). depth (planar, the distance along the view axis) is needed; camera is the
   4x4 camera-to-world matrix, row-major (Blender's matrix_world: looks along local -Z, +Y up);
   fov_deg the horizontal field of view. The first frame, a cut (the camera moved more than
   1 m or turned more than 30 degrees) or a change of size starts afresh. */
LsStatus ls_sequence_denoise(LsSequence *sequence, LsDenoiser *denoiser, size_t height,
                             size_t width, const LsImage *color, const LsImage *albedo,
                             const LsImage *normal, const LsImage *roughness,
                             const LsImage *depth, const float *camera, float fov_deg,
                             const LsImage *output);

/* Free a sequence (NULL is ignored). */
void ls_sequence_free(LsSequence *sequence);

/* The calling thread's last error message ("" if none), valid until its next call. */
const char *ls_last_error(void);

/* Free a denoiser (NULL is ignored). */
void ls_denoiser_free(LsDenoiser *denoiser);

#ifdef __cplusplus
}
#endif

#endif /* LIGHTSPEED_H */
