"""The offscreen path's shader: Workbench-style studio lighting in view space, written for rigfit.

Lighting model (Workbench's "studio" solid lighting, as Blender documents and draws it): up to four view-space
lights, each with a diffuse colour, a specular colour and a wrap ("smooth") factor, plus an ambient colour.
Diffuse per light: clamp((N.L + w) / (1 + w)^2, 0, 1), the division by Workbench's approximate reciprocal (a
bit-trick estimate a few percent low, reproduced so the pixels agree). Specular (when on): normalised
Blinn-Phong with shininess 2^(10 (1 - roughness)(1 - w) + 1), blended toward a wrapped environment term by w^2,
scaled by a Fresnel-like factor; the diffuse part loses the mean specular energy. Back faces are lit with the
flipped normal. Output: linear RGB and the material's alpha (the caller blends and encodes).
"""

from __future__ import annotations

import gpu

_VERTEX = """
void main()
{
  vec4 p_view = view * vec4(pos, 1.0);
  v_pos = p_view.xyz;
  v_nor = mat3(view) * nor;
  v_col = col;
  v_uv = uv;
  gl_Position = proj * p_view;
}
"""

_FRAGMENT = """
float approx_rcp(float v)
{
  return intBitsToFloat(0x7eef370b - floatBitsToInt(v));
}

float wrap_light(float nl, float w)
{
  return clamp((nl + w) * approx_rcp((w + 1.0) * (w + 1.0)), 0.0, 1.0);
}

void main()
{
  vec3 base = (use_texture == 1) ? texture(image, v_uv).rgb * v_col : v_col;
  vec3 N = normalize(v_nor);
  if (!gl_FrontFacing) {
    N = -N;
  }
  vec3 I = (ortho == 1) ? vec3(0.0, 0.0, 1.0) : normalize(-v_pos);
  vec3 colour = base;
  if (flat_light == 0) {
    vec3 diffuse_colour = base;
    vec3 spec_colour = vec3(0.0);
    if (specular == 1) {
      diffuse_colour = mix(base, vec3(0.0), metallic);
      spec_colour = mix(vec3(0.05), base, metallic);
    }
    vec3 diffuse_light = ambient.rgb;
    vec3 specular_light = ambient.rgb;
    vec3 R = -reflect(I, N);
    for (int i = 0; i < 4; i++) {
      vec3 L = light_dir[i].xyz;
      float w = light_diffuse[i].a;
      diffuse_light += wrap_light(dot(L, N), w) * light_diffuse[i].rgb;
      if (specular == 1) {
        float nl = clamp(dot(L, N), 0.0, 1.0);
        float angle = clamp(dot(normalize(L + I), N), 0.0, 1.0);
        float shininess = exp2(10.0 * (1.0 - roughness) * (1.0 - w) + 1.0);
        float blinn = pow(angle, shininess) * nl * (shininess * 0.125 + 1.0);
        float env = wrap_light(dot(L, R), mix(w, 1.0, roughness));
        specular_light += mix(blinn, env, w * w) * light_specular[i].rgb;
      }
    }
    if (specular == 1) {
      float nv = clamp(dot(N, I), 0.0, 1.0);
      float fresnel = exp2(-8.35 * nv) * (1.0 - roughness);
      spec_colour = mix(spec_colour, vec3(1.0), fresnel);
    }
    float spec_energy = dot(spec_colour, vec3(1.0 / 3.0));
    colour = diffuse_light * diffuse_colour * (1.0 - spec_energy) + specular_light * spec_colour;
  }
  fragColor = vec4(colour, alpha);
}
"""


def make_shader() -> gpu.types.GPUShader:
    """Compile the shader (needs a GPU context: in background mode, after one Workbench render)."""
    iface = gpu.types.GPUStageInterfaceInfo("rigfit_offscreen_iface")
    iface.smooth("VEC3", "v_pos")
    iface.smooth("VEC3", "v_nor")
    iface.smooth("VEC3", "v_col")
    iface.smooth("VEC2", "v_uv")
    info = gpu.types.GPUShaderCreateInfo()
    info.push_constant("MAT4", "view")
    info.push_constant("MAT4", "proj")
    info.push_constant("INT", "ortho")
    info.push_constant("INT", "flat_light")
    info.push_constant("INT", "specular")
    info.push_constant("INT", "use_texture")
    info.push_constant("FLOAT", "roughness")
    info.push_constant("FLOAT", "metallic")
    info.push_constant("FLOAT", "alpha")
    info.push_constant("VEC4", "ambient")
    info.push_constant("VEC4", "light_dir", 4)
    info.push_constant("VEC4", "light_diffuse", 4)
    info.push_constant("VEC4", "light_specular", 4)
    info.sampler(0, "FLOAT_2D", "image")
    info.vertex_in(0, "VEC3", "pos")
    info.vertex_in(1, "VEC3", "nor")
    info.vertex_in(2, "VEC3", "col")
    info.vertex_in(3, "VEC2", "uv")
    info.vertex_out(iface)
    info.fragment_out(0, "VEC4", "fragColor")
    info.vertex_source(_VERTEX)
    info.fragment_source(_FRAGMENT)
    return gpu.shader.create_from_info(info)
