#version 330
// The sample-plane quad (z = 0, mm) with its texel coordinates; mvp places it on screen.
uniform mat4 mvp;
in vec3 in_world;
in vec2 in_uv;  // u: column (left = 0), v: image row (back edge = 0)
out vec3 v_world;
out vec2 v_uv;

void main() {
    v_world = in_world;
    v_uv = in_uv;
    gl_Position = mvp * vec4(in_world, 1.0);
}
