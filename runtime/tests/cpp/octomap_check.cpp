// The real liboctomap on LMSC's .bt files (runtime/tests/nav_octomap.rs builds and runs this).
//
//   octomap_check read FILE.bt          reads FILE with OcTree::readBinary; prints "res R", "nodes N",
//                                       "leaves L", then one "x y z size" line per occupied leaf
//   octomap_check write RES FILE.bt     reads "x y z" lines on stdin, marks each point occupied
//                                       (updateNode) in a tree of resolution RES, writes it with
//                                       OcTree::writeBinary
#include <octomap/OcTree.h>

#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <string>

int main(int argc, char** argv) {
  const std::string mode = argc > 1 ? argv[1] : "";
  if (mode == "read" && argc == 3) {
    octomap::OcTree tree(0.1);
    if (!tree.readBinary(argv[2])) {
      std::fprintf(stderr, "octomap_check: readBinary(%s) failed\n", argv[2]);
      return 1;
    }
    size_t leaves = 0;
    for (auto it = tree.begin_leafs(), end = tree.end_leafs(); it != end; ++it)
      if (tree.isNodeOccupied(*it)) ++leaves;
    std::printf("res %.9g\nnodes %zu\nleaves %zu\n", tree.getResolution(), tree.size(), leaves);
    for (auto it = tree.begin_leafs(), end = tree.end_leafs(); it != end; ++it) {
      if (!tree.isNodeOccupied(*it)) continue;
      const octomap::point3d c = it.getCoordinate();
      std::printf("%.6f %.6f %.6f %.6f\n", c.x(), c.y(), c.z(), it.getSize());
    }
    return 0;
  }
  if (mode == "write" && argc == 4) {
    octomap::OcTree tree(std::atof(argv[2]));
    double x, y, z;
    while (std::cin >> x >> y >> z) tree.updateNode(octomap::point3d(x, y, z), true);
    if (!tree.writeBinary(argv[3])) {
      std::fprintf(stderr, "octomap_check: writeBinary(%s) failed\n", argv[3]);
      return 1;
    }
    return 0;
  }
  std::fprintf(stderr, "usage: %s read FILE.bt | write RES FILE.bt < points\n", argv[0]);
  return 2;
}
