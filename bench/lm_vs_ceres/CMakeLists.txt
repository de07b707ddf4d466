# The LM-vs-Ceres measurement of targets/native/levenberg_marquardt.h (see lm_vs_ceres.cc).
cmake_minimum_required(VERSION 3.18)
project(lm_vs_ceres CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_BUILD_TYPE Release)
find_package(Ceres 2.1 REQUIRED)
find_package(Eigen3 REQUIRED)
add_executable(lm_vs_ceres lm_vs_ceres.cc)
target_link_libraries(lm_vs_ceres PRIVATE Ceres::ceres Eigen3::Eigen)
