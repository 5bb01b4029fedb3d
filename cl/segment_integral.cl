/* The closed-form segment integral (common.h, DESIGN.md section 4.2) on arrays: for
 * tests and diagnostics (rendering.segment_integral). Field-neutral. */

__kernel void eval_segment_integral(const int n,
                                    __global const float *thickness_in,   // [n] a
                                    __global const float *thickness_out,  // [n] b
                                    __global float4 *out) {  // [n] psi, 1-psi, zeta, psi-zeta
    int gid = get_global_id(0);
    if (gid >= n) return;
    SegmentIntegral s = segment_integral(thickness_in[gid], thickness_out[gid]);
    out[gid] = (float4)(s.psi, s.one_minus_psi, s.zeta, s.psi_minus_zeta);
}
