// Anisotropic GGX BRDF of Kang et al. 2018, Eq. 2, line for line as pipeline/brdf.py.
// Local frame: x = tangent t, y = bitangent b = n x t, z = normal n.
// f = rho_d / pi + rho_s D F G / (4 (wi.n)(wo.n)); D anisotropic GGX, G separable Smith
// with the anisotropic Lambda, F Schlick with F0 = 0.04.

const float PI = 3.14159265358979323846;
const float GGX_F0 = 0.04;
const float GGX_EPS = 1e-12;

float ggx_distribution(vec3 h, float ax, float ay) {
    float s = (h.x / ax) * (h.x / ax) + (h.y / ay) * (h.y / ay) + h.z * h.z;
    float d = 1.0 / (PI * ax * ay * s * s + GGX_EPS);
    return h.z > 0.0 ? d : 0.0;
}

float smith_lambda(vec3 w, float ax, float ay) {
    float wz2 = max(w.z * w.z, GGX_EPS);
    float a2 = ((ax * w.x) * (ax * w.x) + (ay * w.y) * (ay * w.y)) / wz2;
    return 0.5 * a2 / (sqrt(1.0 + a2) + 1.0);  // sqrt(1 + a2) - 1 without cancellation
}

float smith_g1(vec3 w, float ax, float ay) {
    return 1.0 / (1.0 + smith_lambda(w, ax, ay));
}

float schlick_fresnel(float cos_theta) {
    float c = clamp(cos_theta, 0.0, 1.0);
    return GGX_F0 + (1.0 - GGX_F0) * pow(1.0 - c, 5.0);
}

// D F G / (4 cos_i cos_o) per unit rho_s; zero off the hemisphere.
float specular_lobe(vec3 wi, vec3 wo, float ax, float ay) {
    if (wi.z <= 0.0 || wo.z <= 0.0) return 0.0;
    vec3 h = wi + wo;
    h = h / max(length(h), GGX_EPS);
    float d = ggx_distribution(h, ax, ay);
    float f = schlick_fresnel(dot(wi, h));
    float g = smith_g1(wi, ax, ay) * smith_g1(wo, ax, ay);
    return d * f * g / (4.0 * max(wi.z, GGX_EPS) * max(wo.z, GGX_EPS));
}

float diffuse_lobe(vec3 wi, vec3 wo) {
    return (wi.z > 0.0 && wo.z > 0.0) ? 1.0 / PI : 0.0;
}

// Rows (t, b, n) of the local frame, t re-orthogonalised against n (pipeline.brdf.local_frame).
mat3 local_frame_rows(vec3 normal, vec3 tangent) {
    vec3 n = normalize(normal);
    vec3 t = tangent - dot(tangent, n) * n;
    t = t / max(length(t), GGX_EPS);
    vec3 b = cross(n, t);
    return transpose(mat3(t, b, n));  // row i of the result = i-th basis vector
}
