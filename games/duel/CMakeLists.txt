# The duel game: a C++17 game that trains its fighters through prrd and plays them over gRPC.
# Its network modes use prr's C++ client (client/cpp) on Debian's gRPC (scripts/setup.sh installs it).
cmake_minimum_required(VERSION 3.18)
project(duel LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
add_compile_options(-Wall -Wextra)

# The game's rules, with no network: what the tests and the bench use.
add_library(duel_core STATIC
  src/roles.cpp src/game.cpp src/scripted.cpp src/observation.cpp src/match.cpp src/render.cpp)
target_include_directories(duel_core PUBLIC include)

enable_testing()
add_executable(duel_tests tests/game_test.cpp)
target_link_libraries(duel_tests PRIVATE duel_core)
add_test(NAME duel_rules COMMAND duel_tests)

# The network modes: prr's C++ client library (client/cpp), with the prr.v1 protocol it generates.
add_subdirectory(../../client/cpp "${CMAKE_CURRENT_BINARY_DIR}/prr-client")
add_executable(duel-game src/main.cpp src/cli.cpp src/train.cpp src/play.cpp src/bench.cpp)
target_link_libraries(duel-game PRIVATE duel_core prr::client)
