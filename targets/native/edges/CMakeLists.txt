# rigcal.targets._edges: the disk detector's per-pixel kernels (targets.ellipse), in C++
# with Eigen; header-only dependencies, so the build stays light.
pybind11_add_module(_edges intensity_fit.cc)
# levenberg_marquardt.h, shared with the AprilTag fits
target_include_directories(_edges PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/..)
target_link_libraries(_edges PRIVATE Eigen3::Eigen)
target_compile_options(_edges PRIVATE -O3)
install(TARGETS _edges LIBRARY DESTINATION rigcal/targets)
