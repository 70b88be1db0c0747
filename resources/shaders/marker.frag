#version 330
uniform vec3 color;
out vec4 frag_color;

void main() {
    vec2 c = gl_PointCoord - 0.5;
    if (dot(c, c) > 0.25) discard;
    frag_color = vec4(color, 1.0);
}
