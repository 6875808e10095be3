# The examples of docs/cpp-client.md, built against an installed prr (find_package).
cmake_minimum_required(VERSION 3.18)
project(prr_examples LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(prr 0.1 REQUIRED)
add_executable(get-action get_action.cpp)
target_link_libraries(get-action PRIVATE prr::client)
add_executable(attach-walk attach_walk.cpp)
target_link_libraries(attach-walk PRIVATE prr::client)
