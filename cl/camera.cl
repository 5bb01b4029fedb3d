/* Ray generation, one work-item per pixel (DESIGN.md section 3: OpenCV frame,
 * pixel centres at (i + 0.5, j + 0.5), unit directions).  A window of the image
 * (offset, size) can be generated alone, for training on random crops, and written
 * from ray `first` of the output on, so that windows of several cameras can share one
 * ray buffer (training on patches of many views). */

/* Ray `index`: from the camera centre along camera-frame direction d, rotated into the
 * world and normalized. */
INLINE void write_world_ray(__global const float *c2w,  // [4, 4] row-major camera-to-world
                            float4 d, int index,
                            __global float4 *ray_origins,  // [> index]
                            __global float4 *ray_dirs) {   // [> index]
    float dx = c2w[0] * d.x + c2w[1] * d.y + c2w[2] * d.z;
    float dy = c2w[4] * d.x + c2w[5] * d.y + c2w[6] * d.z;
    float dz = c2w[8] * d.x + c2w[9] * d.y + c2w[10] * d.z;
    float inv_norm = rsqrt(dx * dx + dy * dy + dz * dz);
    ray_origins[index] = (float4)(c2w[3], c2w[7], c2w[11], 0.0f);
    ray_dirs[index] = (float4)(dx * inv_norm, dy * inv_norm, dz * inv_norm, 0.0f);
}

/* Camera-frame direction (not normalized) through the centre of pixel `index` of a
 * window `width` wide at `offset`; intrinsics fx, fy, cx, cy. */
INLINE float4 pinhole_direction(int index, int width, int2 offset, float4 intrinsics) {
    int col = index % width + offset.x;
    int row = index / width + offset.y;
    float x = ((float)col + 0.5f - intrinsics.z) / intrinsics.x;
    float y = ((float)row + 0.5f - intrinsics.w) / intrinsics.y;
    return (float4)(x, y, 1.0f, 0.0f);
}

__kernel void pinhole_rays(const int width, const int height,  /* of the window */
                           const int2 offset,                  /* window origin in pixels */
                           const int first,                    /* output index of its first ray */
                           const float4 intrinsics,            // fx, fy, cx, cy
                           __global const float *c2w,          // [4, 4] row-major camera-to-world
                           __global float4 *ray_origins,       // [first + h*w]
                           __global float4 *ray_dirs) {        // [first + h*w]
    int gid = get_global_id(0);
    if (gid >= width * height) return;
    write_world_ray(c2w, pinhole_direction(gid, width, offset, intrinsics), first + gid,
                    ray_origins, ray_dirs);
}

/* pinhole_rays of n_windows windows of one size, window k from ray k * width * height
 * on, in one launch (the trainer's patches of many views: a launch per patch cost more
 * than its rays). The same arithmetic as pinhole_rays: the same rays to the bit. */
__kernel void pinhole_window_rays(const int width, const int height, /* of each window */
                                  const int n_windows,
                                  __global const int2 *offsets,       // [n_windows] origins
                                  __global const float4 *intrinsics,  // [n_windows] fx fy cx cy
                                  __global const float *c2w,          // [n_windows, 4, 4]
                                  __global float4 *ray_origins,  // [n_windows * h * w]
                                  __global float4 *ray_dirs) {   // [n_windows * h * w]
    int gid = get_global_id(0);
    int pixels = width * height;
    if (gid >= n_windows * pixels) return;
    int window = gid / pixels;
    int local_id = gid - window * pixels;
    float4 d = pinhole_direction(local_id, width, offsets[window], intrinsics[window]);
    write_world_ray(c2w + 16 * window, d, gid, ray_origins, ray_dirs);
}

/* Cameras with distortion: camera-frame rays per pixel, precomputed on the host from
 * the model's exact unprojection, rotated into the world here. */
__kernel void table_rays(const int width, const int height,  /* of the window */
                         const int2 offset,                  /* window origin in pixels */
                         const int first,                    /* output index of its first ray */
                         const int image_width,
                         __global const float *c2w,          // [4, 4] row-major camera-to-world
                         __global const float4 *ray_table,   // [H*W] camera frame, unit
                         __global float4 *ray_origins,       // [first + h*w]
                         __global float4 *ray_dirs) {        // [first + h*w]
    int gid = get_global_id(0);
    if (gid >= width * height) return;
    int col = gid % width + offset.x;
    int row = gid / width + offset.y;
    write_world_ray(c2w, ray_table[row * image_width + col], first + gid, ray_origins,
                    ray_dirs);
}
