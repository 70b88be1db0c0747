#version 330
// Light markers: one point sprite per emitter point, drawn over the relit plane.
uniform mat4 mvp;
uniform float point_size;
in vec3 in_position;

void main() {
    gl_Position = mvp * vec4(in_position, 1.0);
    gl_PointSize = point_size;
}
