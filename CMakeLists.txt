cmake_minimum_required(VERSION 3.25)
project(rigcal LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

find_package(Python COMPONENTS Interpreter Development.Module REQUIRED)
find_package(pybind11 CONFIG REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Ceres 2.1 REQUIRED)

# One native module per Python module folder; a higher module may include a
# lower module's headers (targets -> calib -> rig -> recon), never the reverse.
add_subdirectory(targets)
add_subdirectory(calib)
add_subdirectory(recon)
